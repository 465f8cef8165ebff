# Table 8 (tab:spma_ablation): SPMA internals.
# CI size: the tiny preset, 8 steps on the 30-frame synthetic set (checks the pipeline, not the numbers).
#   python -m t2s sweep notebooks/02_train.ipynb --grid sweeps/ci/spma_internals.yaml --out runs/sweeps/spma_internals-ci
# then render it with notebooks/03_ablations.ipynb (results_dir: runs/sweeps/spma_internals-ci).
table: spma_internals
base:
  preset: tiny
  data_root: runs/data/synth-ci
  synthetic_frames: 30
  max_steps: 8
  threads: 1
runs:
  - {gate: uniform}      # w/o modality gate (uniform weights)
  - {gate: per_query}    # per-query gate instead of sample-level
  - {text_ca: false}     # w/o text cross-attention
  - {topk: 1}
  - {topk: 2}            # the paper's choice
  - {topk: 0}            # soft gating only

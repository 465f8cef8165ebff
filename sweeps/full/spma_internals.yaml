# Table 8 (tab:spma_ablation): SPMA internals.
# Full size: the paper preset (80 epochs) on the real Talk2Sensors data; one GPU per run.
#   python -m t2s sweep notebooks/02_train.ipynb --grid sweeps/full/spma_internals.yaml --out runs/sweeps/spma_internals-full
# then render it with notebooks/03_ablations.ipynb (results_dir: runs/sweeps/spma_internals-full).
table: spma_internals
base:
  preset: paper                    # the paper's model and schedule (GPU)
  data_root: data/talk2sensors     # the real Talk2Sensors root (see README)
  synthetic_frames: 0
  text_encoder: clip               # needs the local CLIP weights file (model.text_options)
  max_steps: 0
  epochs: 80
  threads: 0
runs:
  - {gate: uniform}      # w/o modality gate (uniform weights)
  - {gate: per_query}    # per-query gate instead of sample-level
  - {text_ca: false}     # w/o text cross-attention
  - {topk: 1}
  - {topk: 2}            # the paper's choice
  - {topk: 0}            # soft gating only

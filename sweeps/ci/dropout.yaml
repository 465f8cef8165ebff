# Modality dropout at inference (paper Fig. stat_figures b): TSFormer against the MAFS + sum baseline, each evaluated with every sensor removed in turn.
# CI size: the tiny preset, 8 steps on the 30-frame synthetic set (checks the pipeline, not the numbers).
#   python -m t2s sweep notebooks/02_train.ipynb --grid sweeps/ci/dropout.yaml --out runs/sweeps/dropout-ci
# then render it with notebooks/03_ablations.ipynb (results_dir: runs/sweeps/dropout-ci).
table: dropout
base:
  preset: tiny
  data_root: runs/data/synth-ci
  synthetic_frames: 30
  max_steps: 8
  threads: 1
  dropout_eval: true
runs:
  - {sampler: lrps, fusion: spma}
  - {sampler: mafs, fusion: sum}

# Table 3 (tab:experiment_benchmark): TSFormer per sensor configuration, and the text-free row.
# CI size: the tiny preset, 8 steps on the 30-frame synthetic set (checks the pipeline, not the numbers).
#   python -m t2s sweep notebooks/02_train.ipynb --grid sweeps/ci/sensors.yaml --out runs/sweeps/sensors-ci
# then render it with notebooks/03_ablations.ipynb (results_dir: runs/sweeps/sensors-ci).
table: sensors
base:
  preset: tiny
  data_root: runs/data/synth-ci
  synthetic_frames: 30
  max_steps: 8
  threads: 1
  overrides: [model.query_init=heatmap]   # one query initialisation for every arm
grid:
  sensors: [L, C+L+R5]
runs:
  - {sensors: C+L+R5, text_encoder: none}   # the text-free row

# Table 3 (tab:experiment_benchmark): TSFormer per sensor configuration, and the text-free row.
# Full size: the paper preset (80 epochs) on the real Talk2Sensors data; one GPU per run.
#   python -m t2s sweep notebooks/02_train.ipynb --grid sweeps/full/sensors.yaml --out runs/sweeps/sensors-full
# then render it with notebooks/03_ablations.ipynb (results_dir: runs/sweeps/sensors-full).
table: sensors
base:
  preset: paper                    # the paper's model and schedule (GPU)
  data_root: data/talk2sensors     # the real Talk2Sensors root (see README)
  synthetic_frames: 0
  text_encoder: clip               # needs the local CLIP weights file (model.text_options)
  max_steps: 0
  epochs: 80
  threads: 0
  overrides: [model.query_init=learned]   # one query initialisation for every arm (C has no BEV map for heatmap queries)
grid:
  sensors: [R5, L, L+R5, C+R5, C+L+R5]
runs:
  - {sensors: C}
  - {sensors: C+L+R5, text_encoder: none}   # the text-free row

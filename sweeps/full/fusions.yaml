# Table 6 (tab:fusion_comparison): fusion strategies, all with LRPS.
# Full size: the paper preset (80 epochs) on the real Talk2Sensors data; one GPU per run.
#   python -m t2s sweep notebooks/02_train.ipynb --grid sweeps/full/fusions.yaml --out runs/sweeps/fusions-full
# then render it with notebooks/03_ablations.ipynb (results_dir: runs/sweeps/fusions-full).
table: fusions
base:
  preset: paper                    # the paper's model and schedule (GPU)
  data_root: data/talk2sensors     # the real Talk2Sensors root (see README)
  synthetic_frames: 0
  text_encoder: clip               # needs the local CLIP weights file (model.text_options)
  max_steps: 0
  epochs: 80
  threads: 0
grid:
  fusion: [sum, concat_mlp, cross_attention, gmu, se, spma]

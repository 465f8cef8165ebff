# Table 6 (tab:fusion_comparison): fusion strategies, all with LRPS.
# CI size: the tiny preset, 8 steps on the 30-frame synthetic set (checks the pipeline, not the numbers).
#   python -m t2s sweep notebooks/02_train.ipynb --grid sweeps/ci/fusions.yaml --out runs/sweeps/fusions-ci
# then render it with notebooks/03_ablations.ipynb (results_dir: runs/sweeps/fusions-ci).
table: fusions
base:
  preset: tiny
  data_root: runs/data/synth-ci
  synthetic_frames: 30
  max_steps: 8
  threads: 1
grid:
  fusion: [sum, concat_mlp, cross_attention, gmu, se, spma]

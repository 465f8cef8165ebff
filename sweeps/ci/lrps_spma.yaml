# Table 4 (tab:ablation_main): LRPS x SPMA; the baseline is MAFS with sum fusion.
# CI size: the tiny preset, 8 steps on the 30-frame synthetic set (checks the pipeline, not the numbers).
#   python -m t2s sweep notebooks/02_train.ipynb --grid sweeps/ci/lrps_spma.yaml --out runs/sweeps/lrps_spma-ci
# then render it with notebooks/03_ablations.ipynb (results_dir: runs/sweeps/lrps_spma-ci).
table: lrps_spma
base:
  preset: tiny
  data_root: runs/data/synth-ci
  synthetic_frames: 30
  max_steps: 8
  threads: 1
grid:
  sampler: [mafs, lrps]
  fusion: [sum, spma]

# Table 5 (tab:sampler_comparison): feature samplers, all with SPMA.
# CI size: the tiny preset, 8 steps on the 30-frame synthetic set (checks the pipeline, not the numbers).
#   python -m t2s sweep notebooks/02_train.ipynb --grid sweeps/ci/samplers.yaml --out runs/sweeps/samplers-ci
# then render it with notebooks/03_ablations.ipynb (results_dir: runs/sweeps/samplers-ci).
table: samplers
base:
  preset: tiny
  data_root: runs/data/synth-ci
  synthetic_frames: 30
  max_steps: 8
  threads: 1
grid:
  sampler: [detr3d, mafs, lrps]

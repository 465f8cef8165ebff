# Table 7 (tab:lrps_ablation): LRPS internals.
# CI size: the tiny preset, 8 steps on the 30-frame synthetic set (checks the pipeline, not the numbers).
#   python -m t2s sweep notebooks/02_train.ipynb --grid sweeps/ci/lrps_internals.yaml --out runs/sweeps/lrps_internals-ci
# then render it with notebooks/03_ablations.ipynb (results_dir: runs/sweeps/lrps_internals-ci).
table: lrps_internals
base:
  preset: tiny
  data_root: runs/data/synth-ci
  synthetic_frames: 30
  max_steps: 8
  threads: 1
grid:
  sampler:
    - lrps:no_modulation            # w/o Mod. Factor (plain deformable)
    - lrps:shared_projection        # phi_m -> phi
    - lrps:fixed_temperature        # tau_m = 1
    - lrps:modulation_after_softmax
    - lrps                          # full LRPS

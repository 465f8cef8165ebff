# Table 7 (tab:lrps_ablation): LRPS internals.
# Full size: the paper preset (80 epochs) on the real Talk2Sensors data; one GPU per run.
#   python -m t2s sweep notebooks/02_train.ipynb --grid sweeps/full/lrps_internals.yaml --out runs/sweeps/lrps_internals-full
# then render it with notebooks/03_ablations.ipynb (results_dir: runs/sweeps/lrps_internals-full).
table: lrps_internals
base:
  preset: paper                    # the paper's model and schedule (GPU)
  data_root: data/talk2sensors     # the real Talk2Sensors root (see README)
  synthetic_frames: 0
  text_encoder: clip               # needs the local CLIP weights file (model.text_options)
  max_steps: 0
  epochs: 80
  threads: 0
grid:
  sampler:
    - lrps:no_modulation            # w/o Mod. Factor (plain deformable)
    - lrps:shared_projection        # phi_m -> phi
    - lrps:fixed_temperature        # tau_m = 1
    - lrps:modulation_after_softmax
    - lrps                          # full LRPS

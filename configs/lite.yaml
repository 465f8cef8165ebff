# Sized for 2 CPU cores: the same code path as `paper`, scaled for optimisation steps per
# minute (REFERENCE.md §9): the ImageNet-pretrained EfficientNet-Lite0 camera (batch norm
# frozen) on a half-scale image, where a 1.75 m pedestrian at 30 m spans 5.5 cells of the
# stride-8 level (1495.5 px focal x 1.75 / 30 x 0.5 / 8; 2.7 at quarter scale; synthetic roots
# are written at 0.25 and never enlarged), model.camera_backbone=resnet for the from-scratch
# ResNet-18 at a quarter of the width,
# coarse BEV (0.32 m LiDAR / 0.4 m radar pillars), at most 20k LiDAR points, 30 queries, 3 layers, 64 dims, the small
# trainable text encoder, and reference points from a text-conditioned BEV heatmap.
base: paper
data:
  image_scale: 0.5
  repeat: 1
  num_workers: 0
  cache_dir: samples        # prepared samples, one file a frame (data loading 3x faster), in the
                            # user's cache folder ($T2S_CACHE, else $XDG_CACHE_HOME/t2s, else
                            # ~/.cache/t2s: here ~/.cache/t2s/samples), never in data.root; "" = off
  max_lidar_points: 20000   # random subsample of the in-range LiDAR points (train and eval)
model:
  dim: 64
  num_heads: 4
  num_layers: 3
  num_queries: 30
  ffn_dim: 128
  dropout: 0.0
  text_encoder: small
  camera_backbone: efficientnet_lite0
  camera_frozen_stages: 1   # stem and blocks through C2 (stride 4) not trained (weights loaded only)
  camera_depth: 18
  camera_base_channels: 16
  camera_levels: 3
  lidar_pillar: [0.32, 0.32]
  lidar_bev_channels: [32, 64, 64]
  lidar_bev_blocks: [1, 2, 2]
  lidar_levels: 3
  radar_pillar: [0.4, 0.4]
  radar_levels: 1
  query_init: heatmap
  topk_mode: straight_through   # SPMA's Top-K 2 in the forward pass, the dense gradient: no modality locked out
  heatmap_size: [32, 32]
train:
  epochs: 1000
  batch_size: 4
  lr: 5.0e-4
  scheduler: constant
  warmup_steps: 50
  time_budget_s: 1800
  num_threads: 2
  log_every: 10
  eval_every: 200
  ckpt_every: 200

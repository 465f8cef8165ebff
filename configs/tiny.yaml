# For tests: the smallest model on the lite code path (seconds per run on one CPU thread).
base: lite
data:
  image_scale: 0.5
  cache_dir: ""             # tests write nothing beside their roots
model:
  dim: 32
  num_heads: 2
  num_layers: 2
  num_queries: 8
  ffn_dim: 32
  camera_backbone: resnet   # from scratch, test-sized (lite's camera is EfficientNet-Lite0)
  camera_base_channels: 8
  camera_levels: 2
  lidar_pillar: [1.6, 1.6]
  lidar_bev_channels: [16, 16]
  lidar_bev_blocks: [1, 1]
  lidar_levels: 2
  radar_pillar: [1.6, 1.6]
  heatmap_size: [8, 8]
  text_options: {small: {dropout: 0.0}}   # no dropout anywhere: batched == per-sample (DDP test)
train:
  epochs: 1
  batch_size: 2
  lr: 1.0e-3
  warmup_steps: 0
  time_budget_s: 0
  num_threads: 1
  log_every: 1
  eval_every: 0
  ckpt_every: 0
eval:
  batch_size: 2

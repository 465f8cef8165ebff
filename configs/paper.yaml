# The paper's implementation details (Talk2Sensors, "Implementation Details"): a GPU preset.
# AdamW lr = wd = 1e-4, 80 epochs, batch 2 per GPU (the paper used 4 GPUs: global batch 8),
# gradient clipping at norm 35, RepeatDataset x2, random flip + range filtering,
# 900 queries, 6 decoder layers, 256 dims, ResNet-101 FPN, CLIP ViT-B/32 text, C+L+R5.
# CLIP weights come from a local file: model.text_options={clip_checkpoint: PATH} (t2s.models.text).
data:
  root: data/synth
  train_split: train
  val_split: val
  image_scale: 1.0
  range_filter: true
  flip_prob: 0.5
  repeat: 2
  num_workers: 4
model:
  sensors: C+L+R5
  point_range: [0.0, -25.6, -3.0, 51.2, 25.6, 2.0]
  dim: 256
  num_heads: 8
  num_layers: 6
  num_queries: 900
  ffn_dim: 1024
  dropout: 0.1
  sampler: lrps
  fusion: spma
  text_encoder: clip
  text_hidden: 128
  camera_depth: 101
  camera_levels: 4
  query_init: learned
train:
  epochs: 80
  batch_size: 2
  lr: 1.0e-4
  weight_decay: 1.0e-4
  grad_clip: 35.0
  scheduler: cosine
  log_every: 50
  eval_every: 0
  ckpt_every: 2000
eval:
  score_threshold: 0.1
  nms_threshold: 0.2
  max_boxes: 300

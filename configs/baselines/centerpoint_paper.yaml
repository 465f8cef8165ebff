# CenterPoint (R5) under the paper's fairness rule, the paper's sizes (base: paper): radar
# pillars of 0.2 m (256 x 256 BEV), 256 dims, CLIP text, 900 peaks, 80 epochs.
# CPU sizes: centerpoint.yaml.
base: paper
model:
  sensors: R5
  head: centerpoint
  text_fpn: cross_attention

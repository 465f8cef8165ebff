# CenterPoint (Yin et al., CVPR 2021) on the 5-scan radar (the paper's R5 row) under the
# paper's fairness rule, CPU sizes (base: lite): TSFormer-lite's radar encoder and schedule, a
# BEV centre-heatmap head (t2s.models.heads_bev) whose top model.num_queries peaks are the
# detections, the text by a cross-attention on the radar's FPN maps (model.text_fpn).
# GPU sizes: centerpoint_paper.yaml.
base: lite
model:
  sensors: R5
  head: centerpoint
  text_fpn: cross_attention

# T-RadarNet (Talk2Radar, Guan et al., ICRA 2025) on the 5-scan radar (the paper's R5 row),
# CPU sizes (base: lite): TSFormer-lite's radar encoder and schedule, the text fused into the
# radar maps by T-RadarNet's Gated Graph Fusion (model.text_fpn=gated_graph,
# t2s.models.tradarnet) and CenterPoint's centre head (t2s.models.heads_bev).
# GPU sizes: tradarnet_paper.yaml.
base: lite
model:
  sensors: R5
  head: centerpoint
  text_fpn: gated_graph

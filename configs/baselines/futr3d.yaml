# FUTR3D (Chen et al., CVPRW 2023) under the paper's fairness rule, CPU sizes (base: lite):
# TSFormer-lite's backbones, queries and schedule; the modality-agnostic sampler (MAFS) and
# sum fusion in every decoder layer; the text only through a cross-attention on every FPN
# level of every sensor (model.text_fpn), none in the initial queries (model.text_queries).
# The paper's rows: C+L+R5 (here) and C+R5 (model.sensors=C+R5). GPU sizes: futr3d_paper.yaml.
base: lite
model:
  sensors: C+L+R5
  sampler: mafs
  fusion: sum
  text_fpn: cross_attention
  text_queries: false

# FUTR3D under the paper's fairness rule, the paper's sizes (base: paper): ResNet-101 FPN,
# 900 learned queries, 6 layers, CLIP text, 80 epochs; MAFS + sum, text by the FPN
# cross-attention only. C+L+R5 here, C+R5 with model.sensors=C+R5. CPU sizes: futr3d.yaml.
base: paper
model:
  sensors: C+L+R5
  sampler: mafs
  fusion: sum
  text_fpn: cross_attention
  text_queries: false

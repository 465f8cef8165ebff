# T-RadarNet (R5), the paper's sizes (base: paper): radar pillars of 0.2 m, 256 dims, CLIP
# text, 900 peaks, 80 epochs. CPU sizes: tradarnet.yaml.
base: paper
model:
  sensors: R5
  head: centerpoint
  text_fpn: gated_graph

# The CI sweep run by notebooks/03_ablations.ipynb with its default parameters: four tiny runs
# (sum fusion against SPMA, seeds 0 and 1), each also evaluated with every sensor removed,
# rendered as the fusion table (Table 6 layout), the dropout table and the seed comparison
# (each fusion an arm over its two seeds, SPMA - sum paired by seed). Checks the machinery,
# not the numbers.
table: fusions
base:
  preset: tiny
  data_root: runs/data/synth-ci
  synthetic_frames: 30
  max_steps: 4
  threads: 1
  dropout_eval: true
grid:
  fusion: [sum, spma]
  seed: [0, 1]

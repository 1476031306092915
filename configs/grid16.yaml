# A 4 × 4 grid: interior slots the paper's method cannot reach from its ring
# (paper notes: 0 %, docs/paper-notes.md#limits); mapf-assigned forms it with gains
# derived from the geometry.
name: grid16
description: 4 × 4 grid of 16 agents (paper units), mapf-assigned
units: paper
formation: {shape: grid, rows: 4, cols: 4, spacing: 4.0}
method: mapf-assigned
limits: {s_max: 0.1}
tolerance: 0.059
start:
  box: {lower: [-15, -15], upper: [15, 15]}
  min_separation: 1.0
sim: {dt: 0.05, horizon: 1500, seed: 3}

# 3D: a cube of eight (the paper's sphere phase reaches 0 % on a cube: paper notes,
# docs/paper-notes.md#limits).
name: cube8
description: 2 × 2 × 2 cube of eight agents in 3D (paper units), mapf-assigned
units: paper
formation: {shape: cube, per_side: 2, spacing: 4.0}
method: mapf-assigned
limits: {s_max: 0.1}
tolerance: 0.059
plant:
  F: [2, 4, 1]
  G: [[2, 0, 0], [0, 2, 0], [0, 0, 2]]
leader: {start: [0, 0, 0]}
start:
  box: {lower: [-15, -15, -15], upper: [15, 15, 15]}
  min_separation: 1.0
sim: {dt: 0.05, horizon: 1500, seed: 3}

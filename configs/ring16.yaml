# Sixteen agents on a ring of radius 8 (paper units): with the paper's gains the
# paper's method forms two shells and never switches (paper notes: 0 %, docs/paper-notes.md#limits).
name: ring16
description: 16-slot ring (paper units), mapf-assigned
units: paper
formation: {shape: ring, count: 16, radius: 8.0}
method: mapf-assigned
limits: {s_max: 0.1}
tolerance: 0.059
start:
  box: {lower: [-15, -15], upper: [15, 15]}
  min_separation: 1.0
sim: {dt: 0.05, horizon: 1500, seed: 3}

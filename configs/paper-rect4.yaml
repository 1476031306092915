# The paper's section-4 setup, verbatim (abstract units), read as in the paper notes
# (docs/paper-notes.md):
# four LTI agents (eq. 37) form a 4 × 4 square from random starts.
# `swarmctl fly` flies it on the bundled SITL (the sitl: section at the end): the
# paper's plant F, G is the SITL's, one abstract unit is a metre, one time unit a second.
name: paper-rect4
description: MAPF formation generation, Ma'arif et al. section 4 (rectangle of four)
units: paper
formation:
  offsets: [[-2, -2], [-2, 2], [2, -2], [2, 2]]
method: mapf
gains:
  k_a1: 0.99        # (3)
  k_r1: 2.97        # (4) 6 λ² k_a1 with the paper's λ = √2/2
  k_a2: 0.99        # (5)
  k_r2: 2.30        # (6) k_a2 / 0.43
  k_g: 0.99         # FPF (model) global attraction (paper notes, item 9:
                    # docs/paper-notes.md#item-9)
switch:
  sigma0: 0.01      # the paper gives none; paper notes, item 6 (docs/paper-notes.md#item-6)
  # lambda: defaults to max |Δ_j| = 2√2 (paper notes, item 5: docs/paper-notes.md#item-5)
limits:
  s_max: 0.1        # (7)
tolerance: 0.059    # (8)
plant:              # (1), eq. 37
  F: [2, 4]
  G: [[2, 0], [0, 2]]
leader:
  start: [0, 0]     # the paper's formation centre stays still
start:
  box: {lower: [-10, -10], upper: [10, 10]}
  min_separation: 1.0
sim:
  dt: 0.05
  horizon: 400
  seed: 7
# Flying it (ignored by simulate and compare): the SITL places its vehicles at the
# random start of sim.seed; at S_max = 0.1 m/s the flight takes ~150 s of vehicle time (15 s at speedup 10).
flight:
  altitude: 5.0
  layer_step: 1.0
  max_time: 400
  hold_at_end: 2.0
failsafe:
  min_separation: 0.5
  stale_after: 1.0
sitl:
  speedup: 10            # the in-process SITL and the bridge share one event loop
  dynamics: plant        # the paper's LTI plant F, G above, not a real firmware's response
  boot: realistic        # as the recorded PX4 SIH: armable after ~2.5 s (docs/sitl.md)

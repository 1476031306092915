# Realistic units (metres, seconds): four vehicles form a 10 m square, then the
# formation centre flies 120 m north past a 6 m-radius obstacle 10 m east of its path.
name: obstacle-pass
description: A square of four passes an obstacle beside its path (mapf-assigned)
units: si
formation:
  shape: rectangle
  rows: 2
  cols: 2
  spacing: 10.0
method: mapf-assigned
limits:
  s_max: 4.0              # m/s
tolerance: 0.5            # m
plant:
  F: [0, 0]               # a multicopter's velocity loop has no drift
  G: [[1, 0], [0, 1]]
leader:
  start: [0, 0]
  waypoints: [[0, 120]]
  speed: 2.0              # m/s, below the 0.9 · s_max cap
  start_when: formed
  k_c: 40.0
  rho0: 8.0
  s0: 2.0
  k_t: 0.2
obstacles:
  - {type: circle, center: [10, 60], radius: 6}
start:
  box: {lower: [-30, -30], upper: [30, 30]}
  min_separation: 3.0
sim:
  dt: 0.05
  horizon: 300
  seed: 1

# Eight vehicles of the bundled SITL (PX4 dialect) take off from launch spots on a ring
# 7 m about the origin, form a 2 × 2 × 2 cube 6 m on a side centred at 10 m (layers at 7 and 13 m),
# fly it out 15 m north while climbing 2 m and back, hold, fly to the landing layout
# (each vehicle over a launch spot at its layer, in step) and land.
# Metres and seconds; the controller's frame is [north, east, up] (docs/fly.md,
# "3D formations"). `swarmctl fly --mission configs/cube8-fly.yaml`.
name: cube8-fly
description: A 2 × 2 × 2 cube of eight flies out and back in 3D and lands in a safe order
units: si
formation: {shape: cube, per_side: 2, spacing: 6.0}
method: mapf-assigned
assigned:
  ring_ratio: 0.8         # the Phase-1 ring 4.2 m wide: eight gather on it 3.2 m apart
  repulsion_range_ratio: 0.8  # the repulsion defends 0.8 × 6 / 2 = 2.4 m > the 2 m failsafe
limits:
  s_max: 1.5              # m/s, the norm cap on every commanded velocity (3D). A column's
                          # two vehicles gather side by side and part vertically only after
                          # the switch: at 2.5 m/s their momentum brought them within 1.6-2 m
                          # on the ArduCopter stand-in in about half the flights.
tolerance: 0.5            # m
plant:                    # the SITL's velocity loop: no drift
  F: [0, 0, 0]
  G: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
leader:                   # the formation centre [north, east, up] (m about the origin)
  start: [0, 0, 10]
  waypoints: [[15, 0, 12], [0, 0, 10]]
  speed: 1.0              # m/s
  start_when: formed
  k_c: 40.0
  rho0: 8.0
  s0: 2.0
  k_t: 0.2
# The launch spots (north, east; up is ignored: on the ground), 45° apart on a ring about
# the formation centre, so that Phase 1 gathers the eight evenly on its ring (from a
# 4 × 2 grid they gather in pairs, about 2 m apart).
start:
  positions:
    - [6.47, 2.68, 0]
    - [2.68, 6.47, 0]
    - [-2.68, 6.47, 0]
    - [-6.47, 2.68, 0]
    - [-6.47, -2.68, 0]
    - [-2.68, -6.47, 0]
    - [2.68, -6.47, 0]
    - [6.47, -2.68, 0]
vehicles:
  links: ["udpin:0.0.0.0:14550"]   # used with --no-sitl
  sysids: [1, 2, 3, 4, 5, 6, 7, 8]
flight:
  altitude: 10.0          # m: the take-off layer, and the centre of 2D leader points
  layer_step: 0.0         # launch spots 5.4 m apart: every vehicle climbs to 10 m at once
  max_climb: 1.5          # m/s, the cap on the formation's vertical command
  rate: 20
  hold_at_end: 2.0
  end: land
geofence:
  polygon: [[-30, -30], [-30, 30], [40, 30], [40, -30]]
  min_altitude: 3.0       # under control; the cube's lowest slot is at 7 m
  max_altitude: 30
  lookahead: 2.0
failsafe:
  link_timeout: 3.0
  on_link_loss: continue
  stale_after: 0.5
  min_separation: 2.0     # 3D; also the column radius of the take-off and landing order
sitl:
  autopilot: px4
  speedup: 4
  boot: realistic

# Four vehicles of the bundled SITL (PX4 dialect) form a 12 m × 8 m rectangle at 10 m,
# fly it 60 m north past an obstacle and 40 m east, hold, and land.
# Metres and seconds. `swarmctl fly --mission configs/rect4.yaml` spawns the SITL
# in-process; `--no-sitl` flies whatever vehicles.links reach instead.
name: rect4
description: A rectangle of four flies an L-shaped route past an obstacle (mapf-assigned)
units: si
formation:
  shape: rectangle
  rows: 2
  cols: 2
  spacing: 12.0
  spacing_y: 8.0
method: mapf-assigned
limits:
  s_max: 4.0              # m/s, the norm cap on every commanded velocity
tolerance: 0.5            # m
plant:                    # the SITL's velocity loop: no drift
  F: [0, 0]
  G: [[1, 0], [0, 1]]
leader:                   # the formation centre (north, east metres about the origin)
  start: [0, 0]
  waypoints: [[60, 0], [60, 40]]
  speed: 2.0              # m/s
  start_when: formed
  k_c: 40.0
  rho0: 8.0
  s0: 2.0
  k_t: 0.2
obstacles:
  - {type: circle, center: [30, 12], radius: 4}
start:                    # where the SITL places its vehicles (north, east)
  positions: [[-3, -3], [-3, 3], [3, -3], [3, 3]]
vehicles:
  links: ["udpin:0.0.0.0:14550"]   # used with --no-sitl
  sysids: [1, 2, 3, 4]
flight:
  altitude: 10.0          # m above the origin
  layer_step: 2.0         # vehicle k climbs to 10 + 2k m: no two share a layer while gathering
  rate: 20                # Hz, control ticks and setpoints (vehicle time)
  hold_at_end: 3.0
  end: land
geofence:
  polygon: [[-40, -40], [-40, 80], [100, 80], [100, -40]]
  max_altitude: 40
  lookahead: 2.0
failsafe:
  link_timeout: 3.0
  on_link_loss: continue
  stale_after: 0.5
  min_separation: 2.0
sitl:
  autopilot: px4
  speedup: 4
  boot: realistic         # as the recorded PX4 SIH: armable after ~2.5 s (docs/sitl.md)

# Four real PX4 multicopters fly a 2 × 2 formation (8 m × 8 m) around a 30 m square
# and land. Read docs/flying-real-vehicles.md before flying this, and edit the fence
# to your field first.
#
#   swarmctl validate configs/px4-4.yaml
#   swarmctl simulate --mission configs/px4-4.yaml     # dry run from the `start` layout
#   swarmctl fly --mission configs/px4-4.yaml          # real vehicles: no sitl section
#
# Frame: metres north/east of the origin, which is vehicle 1's home position (set where
# it got its GPS fix) unless flight.origin is given. Lay the vehicles out as in `start`:
# vehicle 1 on the origin, the others 5 m apart to its east.
name: px4-4
description: Four PX4 vehicles fly a 2x2 formation around a 30 m square at 15-24 m, then land
units: si

formation:
  shape: rectangle
  rows: 2
  cols: 2
  spacing: 8.0            # m between neighbours: > 3x typical GPS error plus the airframe size
method: mapf-assigned     # slots are (re)assigned, so no vehicle crosses the formation

limits:
  s_max: 2.0              # m/s, cap on every horizontal velocity command: slow enough to react
  leader_speed_cap: 1.5   # m/s, the formation centre never outruns its vehicles

tolerance: 1.0            # m: "formed" within GPS accuracy (0.5 m is rarely reached on GPS)

plant:                    # the autopilot's velocity loop: velocity follows the command, no drift
  F: [0, 0]
  G: [[1, 0], [0, 1]]

leader:                   # the formation centre (north, east m about the origin)
  start: [10, 7.5]        # forms 10 m north of the launch row, not over the vehicles' heads
  waypoints: [[40, 7.5], [40, 37.5], [10, 37.5], [10, 7.5]]
  speed: 1.5              # m/s along the route
  start_when: formed      # the route starts only once all four are in their slots

# Only `swarmctl simulate` reads this: where the vehicles stand before take-off.
# A flight starts from where the vehicles really are.
start:
  positions: [[0, 0], [0, 5], [0, 10], [0, 15]]

vehicles:
  # One UDP port per vehicle, as PX4 sends its offboard (onboard-mode) MAVLink stream:
  # multi-vehicle SITL instance i sends to 14540 + i, and a companion computer or
  # WiFi bridge per vehicle is usually set up the same way. 0.0.0.0: accept from any
  # interface (the vehicles are on the network, not on this host).
  links:
    - udpin:0.0.0.0:14540
    - udpin:0.0.0.0:14541
    - udpin:0.0.0.0:14542
    - udpin:0.0.0.0:14543
  sysids: [1, 2, 3, 4]    # MAV_SYS_ID of each vehicle, in slot order; all must be heard
  autopilot: px4          # refuse to fly if a HEARTBEAT says otherwise
  connect_timeout: 30     # s to hear every sysid; exit code 4 names the missing ones
  ready_timeout: 120      # s for GPS, home and pre-arm checks on every vehicle
  # signing:              # MAVLink 2 signing, the same key as on every vehicle
  #   key_file: swarm.key # 64 hex digits; relative to this file. Or key_env: SWARM_KEY

flight:
  altitude: 15.0          # m above the origin: clear of trees and people
  layer_step: 3.0         # vehicle k flies at 15 + 3k m (15, 18, 21, 24): climbs never cross
  rate: 20                # Hz: control ticks and velocity setpoints (PX4 needs > 2 Hz)
  max_climb: 1.0          # m/s, the altitude hold's speed limit
  takeoff_timeout: 60     # s for every vehicle to reach its layer
  max_time: 300           # s of formation control before landing regardless
  hold_at_end: 5.0        # s holding the formation at the last waypoint
  end: land               # land where the formation ends (rtl would fly all four to their homes)

geofence:                 # checked by the bridge; set the vehicle's own fence too (GF_*)
  # (north, east) m; at least 13 m beyond every slot at every waypoint and the launch row
  polygon: [[-15, -15], [-15, 55], [60, 55], [60, -15]]
  radius: 75              # m from the origin (like PX4's GF_MAX_HOR_DIST), beyond every slot
  min_altitude: 5.0       # m: a vehicle sinking below this in formation stops the swarm
  max_altitude: 35.0      # m: top layer 24 m plus margin; keep GF_MAX_VER_DIST above it
  lookahead: 2.0          # s: hold when position + command × 2 s would leave the fence

failsafe:
  link_timeout: 3.0       # s without HEARTBEAT or position: the vehicle is lost
  on_link_loss: hold      # a lost vehicle cannot be avoided (no position): everyone holds
  stale_after: 0.5        # s: older positions make the swarm hold at zero velocity
  min_separation: 2.5     # m (3D): closer than this, everyone holds; layers are 3 m apart
  after_hold: land        # after a failsafe hold, land everyone ...
  hold_time: 5.0          # ... after 5 s (time for the pilots to take over instead)
  min_battery: 50         # %: refuse to arm on a half-empty pack
  max_home_distance: 20   # m: a vehicle far from its home has a wrong home or a bad fix

log:                      # flight.jsonl, flight.tlog and the plots, under runs/ (or --out DIR)
  tlog: true              # every MAVLink frame both ways, for MAVExplorer and mavlogdump
  plots: true

"""Ground-station forwarding: QGroundControl, Mission Planner or MAVProxy see the swarm
through the bridge (:mod:`swarmctl.gcs.forwarder`; the decisions in
:mod:`swarmctl.gcs.routing`, the endpoints in :mod:`swarmctl.gcs.peers`)."""

"""Flying a swarm: the orchestration state machine, failsafes and the operator's view.

Layers: ``swarmctl.control`` (pure math) ← this package (when to do what) →
``swarmctl.link`` (MAVLink I/O). Nothing here parses MAVLink, nothing in control
knows about vehicles.
"""

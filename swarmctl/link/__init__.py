"""The bridge's MAVLink side: connections, per-vehicle channels and autopilot dialects.

Independent of the stand-in (``sitl/``): the SITL is the vehicle side, this is the
ground side, so a mistake in one is caught by the other. The two share only
:mod:`swarmctl.link.codec` (framing, signature checks, packing), which imports nothing
else of the bridge.
"""

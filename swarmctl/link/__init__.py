"""The bridge's MAVLink side: connections, per-vehicle channels and autopilot dialects.

Independent of ``sitl/``: the SITL is the vehicle side, this is the ground side, so a
mistake in one is caught by the other.
"""

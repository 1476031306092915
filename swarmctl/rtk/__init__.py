"""RTK corrections: RTCM 3 from a base station, TCP stream or NTRIP caster to every vehicle.

``framing`` cuts a byte stream into checked RTCM 3 frames, ``fragments`` turns a frame
into ``GPS_RTCM_DATA`` messages, ``limiter`` keeps corrections within their share of a
shared radio, ``sources`` reads the bytes (reconnecting by itself) and ``interface``
plugs it all into a flight's port. ``docs/operators-rtk.md`` is the operators' guide.
"""

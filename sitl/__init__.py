"""The bundled SITL stand-in: simulated PX4 and ArduPilot vehicles that speak MAVLink 2.

It is an independent implementation of the vehicle side and shares no code with
``swarmctl``'s link and dialect layers, so that a mistake in one is caught by the other.
"""

"""swarmctl: a MAVLink swarm flight-controller bridge built on the MAPF formation controller."""

__version__ = "0.1.0"

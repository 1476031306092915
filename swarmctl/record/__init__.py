"""Flight records: the JSON Lines flight log written by ``swarmctl fly``, and its figures.

:mod:`swarmctl.record.flightlog` needs only numpy; :mod:`swarmctl.record.plot_flight`
needs matplotlib (the ``plots`` extra), so it is not imported here.
"""

from swarmctl.record.flightlog import (
    FlightLog,
    FlightLogError,
    FlightRecord,
    read_flight_log,
)

__all__ = ["FlightLog", "FlightLogError", "FlightRecord", "read_flight_log"]

"""Mission sections for flying real (or SITL) vehicles: links, flight, geofence, failsafes.

The simulator ignores these; ``swarmctl fly`` needs them (each has defaults, so a
simulator mission is flyable as it is against the standard ports). Every length is in
metres in the shared NED frame (north, east) about the mission origin, altitudes are
metres above the origin, times are vehicle seconds except the waits before control
(``connect_timeout``, ``ready_timeout``, ``takeoff_timeout``: wall seconds).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, PositiveFloat, field_validator, model_validator

from swarmctl.mission.faults import SitlFaultsSpec
from swarmctl.mission.schema_base import NonNegFloat, Section

LatLon = Annotated[list[float], Field(min_length=2, max_length=2)]
LatLonAlt = Annotated[list[float], Field(min_length=3, max_length=3)]
NorthEast = Annotated[list[float], Field(min_length=2, max_length=2)]
SysId = Annotated[int, Field(ge=1, le=254)]


class SigningSpec(Section):
    """A MAVLink 2 signing key: 32 bytes as 64 hex digits, from a file or the environment.

    The key itself is never written in the mission (or any log), only where to find it.
    """

    key_file: str | None = None
    key_env: str | None = None

    @model_validator(mode="after")
    def _one_source(self) -> SigningSpec:
        if (self.key_file is None) == (self.key_env is None):
            raise ValueError("give either 'key_file' or 'key_env'")
        return self

    def load_key(self, base: Path | None = None) -> bytes:
        """The 32-byte key; ValueError says what is wrong (never the key)."""
        if self.key_env is not None:
            text = os.environ.get(self.key_env)
            if text is None:
                raise ValueError(f"environment variable {self.key_env} is not set")
            where = f"environment variable {self.key_env}"
        else:
            path = Path(self.key_file)
            if base is not None and not path.is_absolute():
                path = base / path
            try:
                text = path.read_text().strip()
            except OSError as exc:
                raise ValueError(f"cannot read {path}: {exc.strerror}") from None
            where = str(path)
        try:
            key = bytes.fromhex(text.strip())
        except ValueError:
            raise ValueError(f"{where} does not hold hex digits") from None
        if len(key) != 32:
            raise ValueError(f"{where} holds {len(key)} bytes; a signing key has 32")
        return key


#: A network's name: part of every vehicle's name (``"net:sysid"``) and of MQTT topics.
NetworkName = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,16}$")]


class _Network(Section):
    """What one MAVLink network is: its links, its system ids, its autopilot, its key.
    Both a listed network and the single-network form of ``vehicles`` are one."""

    #: Connection strings: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, serial:DEVICE:BAUD.
    links: Annotated[list[str], Field(min_length=1)] = ["udpin:0.0.0.0:14550"]
    #: The expected system ids, in slot order; default: the first ``count`` to appear.
    sysids: list[SysId] | None = None
    #: How many vehicles to wait for when ``sysids`` is not given (default: one per slot);
    #: one network holds at most 254.
    count: Annotated[int, Field(ge=1, le=254)] | None = None
    #: "auto" takes each vehicle's dialect from its HEARTBEAT; otherwise a mismatch is an error.
    autopilot: Literal["auto", "px4", "ardupilot"] = "auto"
    signing: SigningSpec | None = None
    #: What each of its connections (each entry of ``links``) carries, kbit/s per
    #: direction: one number for both, or ``[up, down]`` (up: to the vehicles). The
    #: bridge fits its setpoint and telemetry rates in 70 % of it and refuses to fly when
    #: even the floors do not fit (docs/flying-real-vehicles.md, "Link budget"). None:
    #: unlimited, unless the stand-in has a ``sitl.radio`` (then that radio's budget).
    link_budget: (
        PositiveFloat | Annotated[list[PositiveFloat], Field(min_length=2, max_length=2)] | None
    ) = None

    @field_validator("links")
    @classmethod
    def _links_parse(cls, links: list[str]) -> list[str]:
        from swarmctl.link.endpoint import Endpoint

        for text in links:
            Endpoint.parse(text)  # EndpointError is a ValueError: named by pydantic
        return links

    @field_validator("sysids")
    @classmethod
    def _unique(cls, sysids: list[int] | None) -> list[int] | None:
        if sysids is not None and len(set(sysids)) != len(sysids):
            raise ValueError("a system id is listed twice")
        return sysids

    @property
    def size(self) -> int | None:
        """How many vehicles it holds, if the mission says (sysids or count)."""
        return len(self.sysids) if self.sysids is not None else self.count


#: The fields of one network, which the single-network form gives at the top of ``vehicles``.
NETWORK_FIELDS = tuple(_Network.model_fields)


class NetworkSpec(_Network):
    """One MAVLink network: its own links and its own system-id space (1..254).

    A system id is one byte, so one network holds at most 254 vehicles; a larger swarm
    flies on several networks (radios, routers), each with its own ids and key.
    """

    #: Its name in the vehicles' names (``"a:7"``); default: its position, 1-based.
    name: NetworkName | None = None


class VehiclesSpec(_Network):
    """Where the vehicles are and who they are.

    One network (the common case) is given by ``links``, ``sysids``/``count``,
    ``autopilot`` and ``signing`` here; several by ``networks``, a list of those
    (slots are filled network by network, in order).
    """

    #: Several MAVLink networks, each with its own links, ids, autopilot and key.
    networks: Annotated[list[NetworkSpec], Field(min_length=1)] | None = None
    #: Spare vehicles (system ids, on the same network and links): connected, checked
    #: and ready on the ground, not flown; one takes the slot of a vehicle that leaves
    #: for good (docs/fly.md, "Spares"). One network only, a planar formation.
    spares: list[SysId] = []
    #: Wall seconds to hear every vehicle.
    connect_timeout: PositiveFloat = 30.0
    #: Wall seconds pre-flight waits for every vehicle to be ready (GPS, home, pre-arm
    #: checks) and to arm (a refused arm is retried until then).
    ready_timeout: PositiveFloat = 90.0

    @model_validator(mode="after")
    def _one_form(self) -> VehiclesSpec:
        if len(set(self.spares)) != len(self.spares):
            raise ValueError("a spare's system id is listed twice")
        if self.spares and self.sysids is not None and set(self.spares) & set(self.sysids):
            raise ValueError("a spare's system id is also one of 'sysids'")
        if self.networks is None:
            return self
        if self.spares:
            raise ValueError("spares fly on one network: give them without 'networks'")
        given = [f for f in NETWORK_FIELDS if f in self.model_fields_set]
        if given:
            raise ValueError(
                f"give either 'networks' or {', '.join(repr(f) for f in given)} "
                "(a network's links, ids, autopilot and signing go in its entry)"
            )
        names = [net.name or str(k + 1) for k, net in enumerate(self.networks)]
        twice = sorted({x for x in names if names.count(x) > 1})
        if twice:
            raise ValueError(f"network name(s) {', '.join(twice)} used twice")
        return self

    def network_list(self) -> list[NetworkSpec]:
        """The networks, each named (the single-network form is one network named "1")."""
        if self.networks is None:
            one = {f: getattr(self, f) for f in NETWORK_FIELDS}
            return [NetworkSpec(name="1", **one)]
        return [
            net if net.name else net.model_copy(update={"name": str(k + 1)})
            for k, net in enumerate(self.networks)
        ]

    @property
    def multi(self) -> bool:
        """Whether there is more than one network (vehicles are then named ``net:sysid``)."""
        return self.networks is not None and len(self.networks) > 1


class FlightSpec(Section):
    """How the flight goes, from take-off to the end action."""

    #: Take-off and formation altitude above the origin (m).
    altitude: PositiveFloat = 10.0
    #: Altitude layers: the k-th vehicle (slot order) flies at altitude + k · layer_step, so
    #: that the gathering phase cannot bring two vehicles to one point.
    layer_step: NonNegFloat = 0.0
    #: Control ticks per vehicle second; velocity setpoints go out at this rate.
    rate: Annotated[float, Field(gt=0, le=100)] = 20.0
    #: Position stream requested from every vehicle (Hz); default: the control rate.
    telemetry_rate: Annotated[float, Field(gt=0, le=100)] | None = None
    #: Proportional gain (1/s) of the altitude hold and its speed limit (m/s).
    altitude_gain: PositiveFloat = 1.0
    max_climb: PositiveFloat = 1.5
    #: Wall seconds each vehicle's take-off may take (per try).
    takeoff_timeout: PositiveFloat = 60.0
    #: Longest the formation control may run (vehicle seconds) before the end action.
    max_time: PositiveFloat = 600.0
    #: Hold the formation this long after the trajectory ends, then the end action.
    hold_at_end: NonNegFloat = 3.0
    end: Literal["land", "rtl"] = "land"
    #: The shared frame's origin (lat°, lon°, alt m AMSL); default: the first vehicle's home.
    origin: LatLonAlt | None = None
    #: Leader waypoints as (lat°, lon°), instead of ``leader.waypoints`` in metres.
    geodetic_waypoints: list[LatLon] | None = None


class GeofenceSpec(Section):
    """Where the swarm may fly: a polygon (north, east in metres or lat/lon) and altitudes."""

    polygon: Annotated[list[NorthEast], Field(min_length=3)] | None = None
    polygon_geodetic: Annotated[list[LatLon], Field(min_length=3)] | None = None
    #: Maximum horizontal distance from the origin (m), as PX4's GF_MAX_HOR_DIST.
    radius: PositiveFloat | None = None
    min_altitude: float | None = None
    max_altitude: PositiveFloat | None = None
    #: A breach is predicted when position + commanded velocity × lookahead leaves the fence.
    lookahead: NonNegFloat = 2.0

    @model_validator(mode="after")
    def _one_polygon(self) -> GeofenceSpec:
        if self.polygon is not None and self.polygon_geodetic is not None:
            raise ValueError("give either 'polygon' or 'polygon_geodetic', not both")
        if (
            self.min_altitude is not None
            and self.max_altitude is not None
            and self.min_altitude >= self.max_altitude
        ):
            raise ValueError("min_altitude must be below max_altitude")
        return self


class FailsafeSpec(Section):
    """What the bridge does when something goes wrong."""

    #: A vehicle is lost after this long (vehicle seconds) without a position (its
    #: HEARTBEATs alone do not keep it: a link that passes only those is lost too).
    link_timeout: PositiveFloat = 3.0
    #: Lost vehicle: fly on without it (slots reassigned), hold everyone, or land
    #: everyone; "rejoin": fly on without it and, once heard again, fly it back into a
    #: free slot (docs/fly.md, "Rejoin").
    on_link_loss: Literal["continue", "rejoin", "hold", "land"] = "continue"
    #: A position older than this makes the swarm hold until fresh again (then link loss).
    stale_after: PositiveFloat = 0.5
    #: Hold when two vehicles (3D distance) come closer than this (m); 0 disables it.
    min_separation: NonNegFloat = 1.0
    #: After a failsafe hold: land everyone after ``hold_time`` ("land"), or stay ("wait").
    after_hold: Literal["land", "wait"] = "land"
    hold_time: NonNegFloat = 5.0
    #: Pre-flight: refuse to arm below this battery charge (percent; 0 disables it).
    min_battery: Annotated[float, Field(ge=0, le=100)] = 20.0
    #: In flight: a vehicle whose battery falls below this (percent) leaves the formation
    #: and lands (docs/fly.md, "Batteries in flight"); 0 disables it.
    min_battery_flight: Annotated[float, Field(ge=0, le=100)] = 0.0
    #: What such a vehicle does from its free layer once nothing is below it: land
    #: there, or return to launch (the autopilot's RTL).
    min_battery_action: Literal["land", "rtl"] = "land"
    #: Largest distance (m) a vehicle may be from its home at pre-flight.
    max_home_distance: PositiveFloat = 1000.0


class LogSpec(Section):
    """The flight's records: ``flight.jsonl`` (per tick) and ``flight.tlog`` (all MAVLink)."""

    #: Output folder; default runs/<mission name>/flight-<UTC date-time>.
    dir: str | None = None
    tlog: bool = True
    #: Write the paper-style figures of the flight when it ends.
    plots: bool = True


class RadioSpec(Section):
    """A SiK telemetry radio in the stand-in (``sitl.radio``; docs/sitl.md, "A SiK
    radio"): the link's byte budget, transmit windows, buffer and RADIO_STATUS."""

    #: Air rate (kbit/s): SiK offers 2 .. 250, 64 by default.
    air_kbps: Annotated[float, Field(gt=0, le=250)] = 64.0
    #: Golay error correction (halves the usable rate).
    ecc: bool = False
    #: MAX_WINDOW: the longest transmit window (ms).
    max_window_ms: Annotated[float, Field(gt=0, le=1000)] = 131.0
    #: One radio for the network (multipoint or one ground modem); False: one per vehicle.
    shared: bool = True


class BatterySpec(Section):
    """The stand-in's battery (``sitl.battery``; docs/sitl.md, "Battery"): it drains with
    flight time and load and is reported as PX4 and ArduPilot report a LiPo."""

    #: Seconds of hover from full to empty.
    capacity_s: PositiveFloat = 1200.0
    #: Drain armed on the ground, as a share of the hover drain.
    idle_share: Annotated[float, Field(ge=0, le=1)] = 0.1
    #: Extra drain per m/s of horizontal speed, as a share of the hover drain.
    load: Annotated[float, Field(ge=0, le=10)] = 0.05
    cells: Annotated[int, Field(ge=1, le=10)] = 4


class SitlSpec(Section):
    """Spawn the bundled SITL stand-in in-process, one vehicle per slot.

    Homes are the mission's ``start`` (positions, or random in the box) about ``home``,
    or a grid ``spacing`` apart; with ``dynamics: plant`` the plant is the mission's ``plant``.
    """

    autopilot: Literal["px4", "ardupilot"] = "px4"
    speedup: PositiveFloat = 1.0
    home: LatLonAlt = [47.397742, 8.545594, 488.0]
    spacing: PositiveFloat = 3.0
    #: "realistic": the stand-in boots as the recorded firmware (ArduCopter armable in
    #: GUIDED after ~41 s simulated, PX4 after ~2.5 s; PX4's unasked streams);
    #: "fast": armable after ``ready_after`` (docs/sitl.md, "Boot and arming").
    boot: Literal["realistic", "fast"] = "realistic"
    #: Fast boot only: simulated seconds until armable.
    ready_after: NonNegFloat = 2.0
    #: "calibrated": the velocity response fitted to the real firmware of ``autopilot``
    #: (docs/sitl.md, "Velocity response"); "plant": the paper's LTI plant, the mission's
    #: ``plant`` F and G with an ideal inner loop.
    dynamics: Literal["calibrated", "plant"] = "calibrated"
    #: Plant dynamics only: a first-order multicopter velocity response.
    multicopter: bool = False
    seed: int = 0
    #: Link and sensor faults of the stand-in for the whole flight
    #: (:mod:`swarmctl.mission.faults`): what ``swarmctl sweep --flight`` sweeps.
    faults: SitlFaultsSpec = SitlFaultsSpec()
    # Vehicles that differ, as a real swarm does (docs/sitl.md, "Vehicles that differ");
    # each off by default. Lists are in the mission's vehicle order; one value: all.
    #: Simulated second each vehicle is powered on: silent before, its ``time_boot_ms``
    #: and its boot start there.
    power_on: NonNegFloat | list[NonNegFloat] | None = None
    #: Metres added to each vehicle's home altitude (ground that is not flat).
    home_altitudes: (
        Annotated[float, Field(ge=-1000, le=1000)]
        | list[Annotated[float, Field(ge=-1000, le=1000)]]
        | None
    ) = None
    #: Take-off climb rates differ by up to this fraction, seeded by ``seed``.
    climb_spread: Annotated[float, Field(ge=0, le=0.5)] = 0.0
    #: PX4: seconds from the ACK of a mode change in AUTO_TAKEOFF to the commander's mode
    #: update; a take-off that completes first wins (AUTO_LOITER). 0: off.
    px4_takeoff_race: Annotated[float, Field(ge=0, le=10)] = 0.0
    #: A SiK telemetry radio between the vehicles and the bridge; None: unlimited links.
    radio: RadioSpec | None = None
    #: A battery that drains with flight time and load; None: the old fixed drain.
    battery: BatterySpec | None = None
    #: Where the spares (``vehicles.spares``) stand (north, east about ``home``), one
    #: each; default: a row ``spacing`` apart, ``2 · spacing`` south of the others.
    spare_positions: list[NorthEast] | None = None

    def standin_options(self, first: int = 0, count: int | None = None) -> dict:
        """The ``SitlConfig`` keywords of the fields above for the stand-in of vehicles
        ``first`` .. ``first + count - 1`` (mission order; a list is sliced, one value
        kept): ``SitlConfig(..., **spec.standin_options(first, n))``."""

        def part(value: float | list[float] | None) -> float | list[float] | None:
            if not isinstance(value, list) or len(value) == 1:
                return value
            return value[first:] if count is None else value[first : first + count]

        return {
            "power_on": part(self.power_on),
            "home_altitudes": part(self.home_altitudes),
            "climb_spread": self.climb_spread,
            "px4_takeoff_race": self.px4_takeoff_race,
            "radio": None if self.radio is None else self.radio.model_dump(),
            "battery": None if self.battery is None else self.battery.model_dump(),
        }

    def vehicle_list_errors(self, n: int) -> list[tuple[str, str]]:
        """The per-vehicle lists against the mission's ``n`` vehicles."""
        errors = []
        for name in ("power_on", "home_altitudes"):
            value = getattr(self, name)
            if isinstance(value, list) and len(value) not in (1, n):
                errors.append((f"sitl.{name}", f"{len(value)} values for {n} vehicles"))
        return errors

"""``sitl.faults``: faults of the bundled SITL stand-in, set for a whole flight.

A fault study (``swarmctl sweep --flight``, docs/sweep.md) sweeps these fields; a
mission flown with ``swarmctl fly`` and a ``sitl:`` section gets them too. They act on
every vehicle of the stand-in from its start (``swarmctl.standin``), except
``cut``, which silences one vehicle's link for a while.

Units are the stand-in's: seconds (not milliseconds), metres, fractions (not percent).
Times are *simulated* seconds of the stand-in, which is the vehicles' own clock
(``time_boot_ms``): at a speedup they pass faster than the wall.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import Field, PositiveFloat, model_validator

from swarmctl.mission.schema_base import NonNegFloat, Section

#: Longest one-way latency (s) accepted: more is a misspelt unit (milliseconds).
MAX_LATENCY = 5.0


class CutSpec(Section):
    """One vehicle's link cut (both directions, nothing passes) for a while.

    ``vehicle`` is its place in the mission's vehicle order, 1-based (the stand-in's
    system id with one network); ``at`` is when the cut starts, in vehicle seconds after
    formation control starts (precisely: after the vehicle's first velocity setpoint,
    which the bridge streams just before it switches to offboard control and starts the
    controller; take-off sends none); ``for`` how long. A fixed time since boot would
    not do: with link loss, arming and take-off take from 15 to over 50 s."""

    vehicle: Annotated[int, Field(ge=1)]
    at: NonNegFloat
    duration: PositiveFloat = Field(alias="for")


class ArmRefusedSpec(Section):
    """One vehicle refuses arming for a while although it reports ready (the stand-in's
    ``arm_refused_for`` fault, docs/sitl.md): ``vehicle`` is its place in the mission's
    vehicle order, 1-based; ``for`` is vehicle seconds from its first arm command."""

    vehicle: Annotated[int, Field(ge=1)]
    duration: PositiveFloat = Field(alias="for")


class BatteryFaultSpec(Section):
    """One vehicle's battery set to ``percent`` ``at`` vehicle seconds after formation
    control starts (timed as ``cut`` is): a pack that runs low mid-flight."""

    vehicle: Annotated[int, Field(ge=1)]
    at: NonNegFloat
    percent: Annotated[float, Field(ge=0, le=100)]


class SitlFaultsSpec(Section):
    """Link and sensor faults of every stand-in vehicle (sitl/faults.py ``Faults``)."""

    #: Fraction of datagrams dropped, each direction drawing its own (0.1 is 10 %).
    loss: Annotated[float, Field(ge=0, lt=1)] = 0.0
    #: Mean length (s) of a fade: the loss then comes in bursts, the whole link of a
    #: vehicle silent both ways for spells of this mean, ``loss`` of the time (the
    #: simple Gilbert model); 0: every datagram is lost or not on its own.
    burst: Annotated[float, Field(ge=0, le=60)] = 0.0
    #: One-way delay of every datagram (s), each direction.
    latency: Annotated[float, Field(ge=0, le=MAX_LATENCY)] = 0.0
    #: Each datagram's delay is ``latency`` ± uniform(``jitter``) s, never below zero.
    #: Also as a share of the latency, ``"50%"`` (± half the latency, whatever it is):
    #: what a sweep over ``latency`` needs to keep the spread proportional.
    jitter: Annotated[float, Field(ge=0, le=MAX_LATENCY)] = 0.0
    #: Standard deviation (m) of the GPS position error on north and east (the height
    #: the autopilots report is the barometer's; white noise is on all three axes).
    gps_noise: Annotated[float, Field(ge=0, le=100)] = 0.0
    #: Its correlation time (s): the error wanders as a first-order Gauss–Markov process
    #: (a receiver's, as the autopilot's estimator reports it); 0: white noise.
    gps_noise_tau: Annotated[float, Field(ge=0, le=3600)] = 60.0
    #: A steady wind [north, east] (m/s) that pushes every vehicle (the velocity loop
    #: does not know it: it shows up as drift the formation control has to cancel).
    wind: Annotated[list[float], Field(min_length=2, max_length=2)] = [0.0, 0.0]
    cut: CutSpec | None = None
    #: One vehicle's arming refused for a while (the window an abort during arming hits).
    arm_refused: ArmRefusedSpec | None = None
    #: One vehicle's battery set low mid-flight.
    battery: BatteryFaultSpec | None = None

    @model_validator(mode="before")
    @classmethod
    def _relative_jitter(cls, data: Any) -> Any:
        if isinstance(data, dict) and isinstance(data.get("jitter"), str):
            data = dict(data)
            data["jitter"] = relative_jitter(data["jitter"], data.get("latency", 0.0))
        return data

    @model_validator(mode="after")
    def _sane(self) -> SitlFaultsSpec:
        if any(abs(w) > 30 for w in self.wind):
            raise ValueError("wind is [north, east] m/s; above 30 m/s no multicopter flies")
        if self.burst and not self.loss:
            raise ValueError("burst is the mean length of the fades of the loss: set loss too")
        return self

    @property
    def any(self) -> bool:
        """Whether any fault is set (a healthy stand-in is left alone)."""
        return bool(
            self.loss
            or self.latency
            or self.jitter
            or self.gps_noise
            or self.cut
            or self.arm_refused
            or self.battery
        ) or any(self.wind)


def relative_jitter(text: str, latency: Any) -> float:
    """``"50%"`` of ``latency`` seconds → seconds; ValueError (named by pydantic) else."""
    number = text.strip().removesuffix("%")
    if number == text.strip():
        raise ValueError(f"jitter is seconds or a share of the latency like '50%', not {text!r}")
    try:
        share, base = float(number) / 100.0, float(latency)
    except (TypeError, ValueError):
        raise ValueError(f"jitter {text!r}: not a percentage of a latency in seconds") from None
    if not 0 <= share <= 1:
        raise ValueError(f"jitter {text!r}: a share of the latency between 0 % and 100 %")
    return share * base


def cut_errors(faults: SitlFaultsSpec, n: int) -> list[tuple[str, str]]:
    """The cut against the mission's ``n`` vehicles: ``(field, problem)`` pairs."""
    errors = []
    if faults.cut is not None and faults.cut.vehicle > n:
        errors.append(("sitl.faults.cut.vehicle", f"vehicle {faults.cut.vehicle} of {n}"))
    if faults.arm_refused is not None and faults.arm_refused.vehicle > n:
        errors.append(
            ("sitl.faults.arm_refused.vehicle", f"vehicle {faults.arm_refused.vehicle} of {n}")
        )
    if faults.battery is not None and faults.battery.vehicle > n:
        errors.append(("sitl.faults.battery.vehicle", f"vehicle {faults.battery.vehicle} of {n}"))
    return errors

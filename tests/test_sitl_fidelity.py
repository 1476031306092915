"""The stand-in's calibrated velocity response against recordings of the real firmware.

The recordings (tests/data/firmware-steps/, extracted from shared/real-firmware by
``benchmarks/fit_velocity_response.py extract``) are ArduCopter SITL and PX4 SIH flying
the same sequence of velocity steps. Each sequence is replayed, step by step with the
recorded starts and durations, through the stand-in's own ``Fleet.step`` and compared
with what the firmware did: RMS error per axis and the 10/63/90 % times and final ratio
of every step (the table in docs/sitl.md, "Velocity response"). The bounds are what the
fitted model achieves, not targets loosened to pass. One test flies a step over UDP
through the whole stand-in (its vehicle logic included) and checks it responds the same.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from sitl_client import run_sitl, velocity_ned

from swarmctl_sitl import calibration as cal
from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.fleet import ARDUCOPTER, PX4_SIH, RESPONSES, Dynamics

M = mavlink
DATA = Path(__file__).parent / "data" / "firmware-steps"

#: RMS error (m/s) per axis N, E, D the calibrated model achieves (+ rounding up).
RMS_BOUND = {"ardupilot": (0.06, 0.04, 0.015), "px4": (0.06, 0.11, 0.06)}


def recording(flavour: str) -> cal.Recording:
    return cal.load(DATA / f"{flavour}.json")


def calibrated(flavour: str) -> Dynamics:
    """What a flying mission's SITL of this flavour gets by default (F = 0, G = I)."""
    return SitlConfig(autopilot=flavour, dynamics=Dynamics(F=[0, 0], G=np.eye(2))).dynamics


def test_missions_get_their_flavours_calibrated_response_by_default() -> None:
    assert SitlConfig(autopilot="ardupilot").dynamics.response is ARDUCOPTER
    assert SitlConfig(autopilot="px4").dynamics.response is PX4_SIH
    assert SitlConfig(dynamics_model="plant").dynamics.response is None
    with pytest.raises(ValueError):
        SitlConfig(dynamics_model="ideal")


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_replayed_sequence_matches_the_recording_per_axis(flavour: str) -> None:
    rec = recording(flavour)
    sim = cal.replay_fleet(rec, calibrated(flavour))
    err = cal.rms(rec, sim)
    assert np.all(err <= RMS_BOUND[flavour]), f"RMS N/E/D {np.round(err, 3)}"
    assert np.all(err <= 0.2)


def step_pairs(flavour: str) -> list[tuple[cal.StepMetrics, cal.StepMetrics]]:
    rec = recording(flavour)
    sim = cal.replay_fleet(rec, calibrated(flavour))
    w = cal.window(rec)
    real = cal.step_metrics(rec.steps, rec.t[w], rec.v[w])
    ours = cal.step_metrics(rec.steps, rec.t[w], sim)
    assert [a.v for a in real] == [b.v for b in ours] and len(real) == 6
    return list(zip(real, ours, strict=True))


def close(a: float, b: float, tol: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or abs(a - b) <= tol


def test_arducopter_steps_dead_time_lag_and_acceleration_limit() -> None:
    for real, ours in step_pairs("ardupilot"):
        for x, y in ((real.t10, ours.t10), (real.t63, ours.t63), (real.t90, ours.t90)):
            assert close(x, y, 0.1), (real, ours)
        assert abs(real.final - ours.final) <= 0.035, (real, ours)
        assert abs(real.overshoot - ours.overshoot) <= 0.035, (real, ours)
    # The 4 m/s step is acceleration limited: slower than the 2 m/s ones, as recorded.
    pairs = {tuple(r.v): o for r, o in step_pairs("ardupilot")}
    assert pairs[(4, 0, 0)].t90 - pairs[(2, 0, 0)].t90 > 0.4


def test_px4_sih_steps_fast_start_and_horizontal_deficit() -> None:
    for real, ours in step_pairs("px4"):
        if real.v[2] == 0:  # horizontal: a quick start, settles 10-20 % short
            assert close(real.t10, ours.t10, 0.05), (real, ours)
            assert close(real.t63, ours.t63, 0.17), (real, ours)
            assert close(real.t90, ours.t90, 0.0), (real, ours)  # neither reaches 90 %
            assert abs(real.final - ours.final) <= 0.05, (real, ours)
            assert 0.75 < ours.final < 0.9
        else:
            # Vertical: as quick as recorded, but symmetric: the firmware's climb settles
            # at 0.88 and its descent at 1.12 of the command, the model at ~0.99 for both.
            assert close(real.t10, ours.t10, 0.05), (real, ours)
            assert close(real.t63, ours.t63, 0.1), (real, ours)
            assert abs(real.final - ours.final) <= 0.14, (real, ours)


# --- over UDP, through the whole stand-in ---------------------------------------------------
def _received_setpoints(vehicle) -> list[tuple[float, float]]:
    """(vehicle time, north velocity) of every local setpoint ``vehicle`` takes, as it
    takes it: the step starts when the stand-in received it, which a process stall
    between the test's send and the stand-in's read moves by a tenth of a second."""
    seen: list[tuple[float, float]] = []
    take = vehicle.on_local_target

    def on_local_target(m, t: float) -> None:
        seen.append((t, m.vx))
        take(m, t)

    vehicle.on_local_target = on_local_target
    return seen


async def _fly_step(flavour: str) -> tuple[cal.Recording, Dynamics]:
    """Take off, hover on a zero velocity stream, then [2, 0, 0] for 5 s; the recorded
    LOCAL_POSITION_NED velocity and the step's vehicle-time start."""
    step = [2.0, 0.0, 0.0]
    current = [0.0, 0.0, 0.0]
    async with run_sitl(flavour, speedup=5.0) as h:
        f = h.sitl.fleet
        received = _received_setpoints(h.vehicle())
        if flavour == "ardupilot":
            h.send(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1))
        await h.until(lambda: h.vehicle().ready(h.t), 15, "ready")
        if flavour == "ardupilot":
            assert (await h.set_mode(4)).result == M.MAV_RESULT_ACCEPTED  # GUIDED
        assert (await h.arm()).result == M.MAV_RESULT_ACCEPTED
        alt = 5.0 if flavour == "ardupilot" else float(h.sitl.homes[0, 2]) + 5.0
        ack = await h.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        await h.until(lambda: -f.pos[0, 2] > 4.8 and f.takeoff_alt[0] == 0, 20, "take-off")
        task = h.stream(lambda: velocity_ned(*current)(), 20.0)
        try:
            await h.sleep(1.0)
            if flavour == "px4":
                h.send(velocity_ned(*current)())  # fresh, as test_sitl_px4.start_offboard
                ack = await h.set_mode(6)
                assert ack.result == M.MAV_RESULT_ACCEPTED
            await h.sleep(4.0)
            since = h.mark()
            current[:] = step
            await h.sleep(5.0)
        finally:
            task.cancel()
        start = next(t for t, vx in received if vx == step[0])
        msgs = h.received("LOCAL_POSITION_NED", since)
        dynamics = h.sitl.fleet.dyn
    t = np.array([m.time_boot_ms / 1000 for m in msgs])
    v = np.array([[m.vx, m.vy, m.vz] for m in msgs])
    steps = [{"start": start, "v": step, "duration": 5.0}]
    return cal.Recording(flavour, "stand-in over UDP", steps, t, v), dynamics


@pytest.mark.integration
@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_stand_in_over_udp_flies_the_calibrated_step(flavour: str) -> None:
    flown, dynamics = asyncio.run(_fly_step(flavour))
    assert dynamics.response is RESPONSES[flavour]
    w = cal.window(flown)
    assert w.sum() > 30
    # The same step replayed through the dynamics alone, and the firmware's own.
    replay = cal.replay_fleet(flown, dynamics)
    # Timed from the setpoint's arrival, the two differ by the integration only (~0.001).
    assert np.all(cal.rms(flown, replay) <= 0.01), cal.rms(flown, replay)
    ours = cal.step_metrics(flown.steps, flown.t[w], flown.v[w])[0]
    real = next(r for r, _ in step_pairs(flavour) if r.v == [2, 0, 0])
    assert close(real.t10, ours.t10, 0.15) and close(real.t63, ours.t63, 0.2), (real, ours)

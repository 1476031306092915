"""Fault injection of the SITL stand-in, seen by a pymavlink ground station over real UDP.

Each test starts the SITL in-process (``asyncio.run``) with vehicle i sending its API
link to 127.0.0.1:P + i, where a ground station (pymavlink framing on a real socket,
in the same event loop) listens and sends commands back. Times are simulated seconds
unless they say wall; bounds are generous and never depend on machine speed.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import statistics
from collections.abc import AsyncIterator

import numpy as np
import pymap3d
import pytest
from pymavlink.dialects.v20 import common as mavlink
from udp_ports import bind_consecutive
from waiting import sim_wait, until

from swarmctl import timebase
from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.faults import Faults, apply_schedule, drive, gauss_markov
from swarmctl_sitl.fleet import GRAVITY
from swarmctl_sitl.server import Sitl

M = mavlink
GPI = "GLOBAL_POSITION_INT"
SPEEDUP = 10.0


# --- a ground station ---------------------------------------------------------------------


class Gcs(asyncio.DatagramProtocol):
    """Vehicle ``index``'s ground station: what it received, and commands to send."""

    def __init__(self, sitl: Sitl, index: int) -> None:
        self.sitl = sitl
        self.index = index
        self.sysid = sitl.vehicles[index].sysid
        self.tx = M.MAVLink(None, 255, M.MAV_COMP_ID_MISSIONPLANNER)
        self.rx = M.MAVLink(None, 0, 0)
        self.rx.robust_parsing = True
        self.datagrams: list[tuple[float, bytes]] = []  # (wall, datagram)
        self.msgs: list[tuple[float, float, mavlink.MAVLink_message]] = []  # (wall, sim, msg)
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        now = timebase.now()
        self.datagrams.append((now, data))
        for m in self.rx.parse_buffer(data) or []:
            if m.get_type() != "BAD_DATA":
                self.msgs.append((now, self.sitl.sim_time, m))

    @property
    def vehicle_addr(self) -> tuple[str, int]:
        return self.sitl.links_of[self.sysid][0].bind

    def send(self, msg: mavlink.MAVLink_message) -> bytes:
        buf = msg.pack(self.tx)
        self.tx.seq = (self.tx.seq + 1) % 256
        self.transport.sendto(buf, self.vehicle_addr)
        return buf

    def of(self, kind: str, since: int = 0) -> list[mavlink.MAVLink_message]:
        return [m for _, _, m in self.msgs[since:] if m.get_type() == kind]

    def after(self, kind: str, t: float) -> list[mavlink.MAVLink_message]:
        """Messages of ``kind`` that arrived at simulated time ``t`` or later."""
        return [m for _, sim, m in self.msgs if sim >= t and m.get_type() == kind]

    async def command(
        self, cmd: int, *params: float, timeout: float = 1.0
    ) -> mavlink.MAVLink_message | None:
        """Send COMMAND_LONG; its COMMAND_ACK, or None after ``timeout`` wall seconds."""
        p = [*params, *[0.0] * (7 - len(params))]
        start = len(self.msgs)
        self.send(M.MAVLink_command_long_message(self.sysid, 1, cmd, 0, *p))
        deadline = timebase.now() + timeout
        while timebase.now() < deadline:
            for m in self.of("COMMAND_ACK", start):
                if m.command == cmd:
                    return m
            await asyncio.sleep(0.003)
        return None


@contextlib.asynccontextmanager
async def running(
    count: int, speedup: float = SPEEDUP, autopilot: str = "px4", **kw
) -> AsyncIterator[tuple]:
    """A SITL of ``count`` vehicles and one ground station each; checks its health.

    PX4: vehicle i sends to P + i; ArduPilot: to P + 10 i, and streams once asked.
    """
    loop = asyncio.get_running_loop()
    errors: list[dict] = []
    loop.set_exception_handler(lambda _loop, ctx: errors.append(ctx))
    px4 = autopilot == "px4"
    socks = bind_consecutive(count, 1 if px4 else 10)
    port = socks[0].getsockname()[1]
    cfg = SitlConfig(
        count=count,
        autopilot=autopilot,
        api_port=port,
        api_bind=0,
        gcs_port=0,
        ardupilot_port=port,
        speedup=speedup,
        ready_after=0.5,
        **kw,
    )
    async with Sitl(cfg) as sitl:
        gcs: list[Gcs] = []
        for i, s in enumerate(socks):
            _, proto = await loop.create_datagram_endpoint(lambda i=i: Gcs(sitl, i), sock=s)
            gcs.append(proto)
        try:
            if not px4:  # ArduCopter streams what it is asked for (here: all, 10 Hz)
                await until(lambda: all(g.of("HEARTBEAT") for g in gcs), 5, "heartbeats")
                for g in gcs:
                    g.send(
                        M.MAVLink_request_data_stream_message(
                            g.sysid, 1, M.MAV_DATA_STREAM_ALL, 10, 1
                        )
                    )
            await until(lambda: all(g.of(GPI) for g in gcs), 5, "first telemetry")
            await sim_wait(sitl, 0.6)  # past ready_after: GPS fix, armable
            yield sitl, gcs
            assert all(not t.done() for t in sitl._tasks), "a SITL ticker died"
        finally:
            for g in gcs:
                g.transport.close()
    assert not errors, errors


def gpi_rate(g: Gcs, t0: float, t1: float) -> float:
    """GLOBAL_POSITION_INT received per expected one (10 Hz) stamped in [t0, t1)."""
    n = sum(1 for m in g.of(GPI) if t0 <= m.time_boot_ms / 1000 < t1)
    return n / ((t1 - t0) * 10.0)


def seqs(g: Gcs) -> list[int]:
    return [d[4] for _, d in g.datagrams if d[:1] == b"\xfd"]


# --- loss -------------------------------------------------------------------------------
@pytest.mark.integration
def test_loss_half_of_the_telemetry_arrives() -> None:
    async def main() -> None:
        async with running(2) as (sitl, (g0, g1)):
            sitl.vehicles[0].faults.loss = 0.5
            t0 = sitl.sim_time + 0.05
            await sim_wait(sitl, 12.0)
            t1 = sitl.sim_time - 0.2
            lossy, clean = gpi_rate(g0, t0, t1), gpi_rate(g1, t0, t1)
            assert 0.3 < lossy < 0.7, lossy
            assert clean > 0.85, clean
            assert sitl.links_of[sitl.vehicles[0].sysid][0].counters.dropped_by_faults > 30
            # Half the commands get through, and half of their ACKs come back.
            v0 = sitl.vehicles[0]
            before, start = v0.counters["commands"], len(g0.msgs)
            for _ in range(40):
                g0.send(
                    M.MAVLink_command_long_message(
                        v0.sysid, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 0, 0, 0, 0, 0, 0, 0
                    )
                )
            await sim_wait(sitl, 2.0)
            got = v0.counters["commands"] - before
            acks = len(g0.of("COMMAND_ACK", start))
            assert 8 < got < 32 and 0 < acks < got, (got, acks)

    asyncio.run(main())


def _runs(lost: list[bool]) -> list[int]:
    """Lengths of the runs of consecutive losses."""
    return [len(list(g)) for k, g in itertools.groupby(lost) if k]


@pytest.mark.parametrize("burst", [0.0, 0.5, 2.0])
def test_bursty_loss_keeps_its_mean_and_comes_in_fades_of_the_burst_length(burst) -> None:
    """The simple Gilbert model in time: loss 0.2 is the share lost, whatever the burst;
    with ``burst`` the losses come in runs of ``burst`` seconds on average."""
    import random

    f, rng = Faults(loss=0.2, burst=burst), random.Random(7)
    dt, n = 0.01, 400_000  # 100 datagrams a second for 4000 s
    lost = [f.drops(rng, k * dt) for k in range(n)]
    assert sum(lost) / n == pytest.approx(0.2, abs=0.02)
    runs = _runs(lost)
    if burst:
        assert statistics.mean(runs) * dt == pytest.approx(burst, rel=0.15)
    else:  # independent: geometric runs of mean 1 / (1 - loss)
        assert statistics.mean(runs) == pytest.approx(1.25, rel=0.05)
    f.clear()
    assert not f.drops(rng, n * dt) and f.burst == 0.0


@pytest.mark.integration
def test_a_fade_silences_the_vehicle_both_ways_while_it_lasts() -> None:
    """Over UDP at 20 % loss in fades of 1 s: a stream arrives in whole seconds with
    second-long holes (white loss of the same mean leaves none over 0.3 s), and the
    share that arrives is still about 0.8."""

    async def main() -> None:
        async with running(2) as (sitl, (g0, g1)):
            sitl.vehicles[0].faults.loss = 0.2
            sitl.vehicles[0].faults.burst = 1.0
            t0 = sitl.sim_time + 0.05
            await sim_wait(sitl, 40.0)
            t1 = sitl.sim_time - 0.2
            assert 0.6 < gpi_rate(g0, t0, t1) < 0.95
            assert gpi_rate(g1, t0, t1) > 0.85
            stamps = sorted(
                m.time_boot_ms / 1000 for m in g0.of(GPI) if t0 <= m.time_boot_ms / 1000 < t1
            )
            holes = [b - a for a, b in itertools.pairwise(stamps) if b - a > 0.3]
            assert len(holes) >= 3 and max(holes) > 0.8, holes

    asyncio.run(main())


@pytest.mark.integration
def test_total_loss_nothing_arrives_and_commands_are_not_acted_on() -> None:
    async def main() -> None:
        async with running(2) as (sitl, (g0, g1)):
            v = sitl.vehicles[0]
            v.faults.loss = 1.0
            await sim_wait(sitl, 0.5)  # in-flight datagrams land
            n0, n1 = len(g0.datagrams), len(g1.datagrams)
            commands = v.counters["commands"]
            for _ in range(3):
                assert await g0.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=0.2) is None
            await sim_wait(sitl, 3.0)
            assert len(g0.datagrams) == n0  # nothing at all
            assert len(g1.datagrams) > n1 + 50  # the other vehicle streams on
            assert v.counters["commands"] == commands
            assert not sitl.fleet.armed[0]
            v.faults.loss = 0.0
            ack = await g0.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
            assert sitl.fleet.armed[0]

    asyncio.run(main())


# --- latency and jitter -------------------------------------------------------------------
@pytest.mark.integration
def test_latency_delays_both_directions_and_jitter_spreads_it() -> None:
    speedup = 5.0

    async def main() -> None:
        async with running(3, speedup=speedup) as (sitl, gcs):
            latency = 0.5
            sitl.vehicles[1].faults.latency = latency
            sitl.vehicles[2].faults.latency = latency
            sitl.vehicles[2].faults.jitter = 0.3
            start = [len(g.msgs) for g in gcs]
            t_set = sitl.sim_time + 0.02  # what was sent before arrives undelayed
            # Round trip of a command and its ACK: 2 × latency / speedup on the loop's
            # clock (the one the stand-in's time is speedup × of).
            loop = asyncio.get_running_loop()
            rtt = []
            for g in gcs[:2]:
                t = loop.time()
                ack = await g.command(M.MAV_CMD_REQUEST_MESSAGE, 0, timeout=2.0)
                assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
                rtt.append(loop.time() - t)
            expected = 2 * latency / speedup  # 0.2 s wall
            assert rtt[0] < 0.5 * expected, rtt
            assert 0.8 * expected < rtt[1] < expected + 0.5, rtt
            await sim_wait(sitl, 6.0)
            # One way: a message's age on arrival (simulated time now − its stamp).
            ages = [
                [
                    sim - m.time_boot_ms / 1000
                    for _, sim, m in g.msgs[s:]
                    if m.get_type() == GPI and m.time_boot_ms / 1000 > t_set
                ]
                for g, s in zip(gcs, start, strict=True)
            ]
            assert all(len(a) > 30 for a in ages)
            # Robust statistics: a busy event loop delays the odd datagram in wall time.
            mid = [statistics.median(a) for a in ages]
            iqr = [float(np.subtract(*np.percentile(a, [75, 25]))) for a in ages]
            assert mid[0] < 0.1, mid
            assert latency - 0.1 < mid[1] < latency + 0.15, mid
            assert latency - 0.1 < mid[2] < latency + 0.15, mid
            assert iqr[1] < 0.1, iqr
            assert iqr[2] > 0.2, iqr  # uniform ±0.3: 0.3
            lo, hi = np.percentile(ages[2], [5, 95])
            assert latency - 0.3 - 0.05 < lo and hi < latency + 0.3 + 0.1, (lo, hi)

    asyncio.run(main())


# --- duplication and reordering -----------------------------------------------------------
@pytest.mark.integration
def test_duplicates_and_reordering_show_in_sequence_numbers() -> None:
    async def main() -> None:
        async with running(3) as (sitl, gcs):
            sitl.vehicles[0].faults.duplicate = 0.3
            sitl.vehicles[1].faults.reorder = 0.3
            start = [len(g.datagrams) for g in gcs]
            await sim_wait(sitl, 5.0)
            stats = []
            for g, s in zip(gcs, start, strict=True):
                seq = [d[4] for _, d in g.datagrams[s:]]
                steps = [(b - a) % 256 for a, b in itertools.pairwise(seq)]
                dup = sum(1 for d in steps if d == 0)
                back = sum(1 for d in steps if d > 128)  # a step backwards
                stats.append((dup, back, len(seq)))
            (dup0, back0, n0), (dup1, back1, n1), (dup2, back2, _n2) = stats
            assert 0.15 * n0 < dup0 < 0.45 * n0 and back0 == 0, stats
            assert back1 > 0.05 * n1 and dup1 == 0, stats
            assert dup2 == 0 and back2 == 0, stats
            # A duplicate is the very same datagram, twice.
            d0 = [d for _, d in gcs[0].datagrams[start[0] :]]
            assert any(a == b for a, b in itertools.pairwise(d0))

    asyncio.run(main())


# --- link cut -----------------------------------------------------------------------------
@pytest.mark.integration
def test_link_cut_window_silences_both_directions() -> None:
    async def main() -> None:
        async with running(1) as (sitl, (g,)):
            v = sitl.vehicles[0]
            a = sitl.sim_time + 1.0
            b = a + 2.0
            v.faults.cut(a, b)
            await until(lambda: sitl.sim_time >= a + 0.5, 5, "inside the cut")
            commands = v.counters["commands"]
            assert await g.command(M.MAV_CMD_REQUEST_MESSAGE, 0, timeout=0.1) is None
            assert v.counters["commands"] == commands  # not acted on
            await until(lambda: sitl.sim_time >= b + 1.0, 5, "after the cut")
            stamps = [m.time_boot_ms / 1000 for m in g.of(GPI)]
            assert any(t < a for t in stamps) and any(t >= b for t in stamps)
            assert not [t for t in stamps if a + 0.001 <= t < b - 0.001]  # whole ms
            # Nothing at all arrived during the window (wall time, 10 % margin each side).
            w = [
                w for w, _, m in g.msgs if a + 0.1 < (w - sitl._wall0) * sitl.cfg.speedup < b - 0.1
            ]
            assert not w
            assert gpi_rate(g, b, b + 0.9) > 0.8
            ack = await g.command(M.MAV_CMD_REQUEST_MESSAGE, 0)
            assert ack is not None

    asyncio.run(main())


# --- GPS ----------------------------------------------------------------------------------
def ned_of(m: mavlink.MAVLink_message, home) -> tuple[float, float, float]:
    return pymap3d.geodetic2ned(m.lat / 1e7, m.lon / 1e7, m.alt / 1000, *home)


def test_the_gps_error_wanders_with_its_correlation_time_and_size() -> None:
    """gauss_markov: stationary s.d. sigma, autocorrelation exp(-lag / tau); tau 0 white."""
    rng = np.random.default_rng(5)
    dt, steps = 0.5, 40_000  # 20 000 s: 333 correlation times of 60 s
    sigma, tau = np.array([2.0, 0.5]), np.array([60.0, 0.0])
    e = sigma[:, None] * rng.normal(size=(2, 3))
    series = np.empty((steps, 2, 3))
    for k in range(steps):
        e = gauss_markov(e, dt, sigma, tau, rng.normal(size=(2, 3)))
        series[k] = e
    sd = series.std(axis=0)
    assert np.all(np.abs(sd[0] / 2.0 - 1) < 0.15) and np.all(np.abs(sd[1] / 0.5 - 1) < 0.03)

    def autocorrelation(x: np.ndarray, lag: int) -> float:
        return float(np.corrcoef(x[:-lag], x[lag:])[0, 1])

    for axis in range(3):
        slow, white = series[:, 0, axis], series[:, 1, axis]
        assert abs(autocorrelation(slow, 2) - math.exp(-1 / 60)) < 0.01  # 1 s apart
        assert abs(autocorrelation(slow, 120) - math.exp(-1)) < 0.12  # 60 s apart
        assert abs(autocorrelation(white, 1)) < 0.03


def test_the_stand_ins_gps_error_is_one_per_instant_and_moves_slowly() -> None:
    sitl = Sitl(SitlConfig(count=2, autopilot="px4", seed=3))
    sitl.vehicles[0].faults.gps_noise = 2.0
    first = sitl._gps_noise()
    assert np.all(first[1] == 0) and np.any(first[0] != 0)
    assert np.array_equal(sitl._gps_noise(), first)  # every message of one instant
    sitl.sim_time += 0.1  # one position message later: ~0.1 m (white noise: ~2.8 m)
    step = np.abs(sitl._gps_noise()[0] - first[0])
    assert np.all(step < 0.5) and np.any(step > 0)
    # Horizontal: the reported height is the barometer's (white noise keeps all three).
    assert first[0, 2] == 0.0 and np.all(first[0, :2] != 0)


@pytest.mark.integration
def test_gps_noise_scatters_positions_around_truth() -> None:
    async def main() -> None:
        async with running(2) as (sitl, gcs):
            sigma = 2.0
            sitl.vehicles[0].faults.gps_noise = sigma
            sitl.vehicles[0].faults.gps_noise_tau = 0.0  # white: a new draw every message
            start = [len(g.msgs) for g in gcs]
            await sim_wait(sitl, 20.0)
            for i, (g, s) in enumerate(zip(gcs, start, strict=True)):
                home = sitl.vehicles[i].home  # on the ground at home: truth is (0, 0, 0)
                assert sitl.fleet.pos[i].tolist() == [0.0, 0.0, 0.0]
                pts = [ned_of(m, home) for m in g.of(GPI, s + 5)]
                assert len(pts) > 100
                for axis in range(3):
                    vals = [p[axis] for p in pts]
                    sd, mean = statistics.pstdev(vals), statistics.fmean(vals)
                    if i == 0:
                        assert 0.7 * sigma < sd < 1.3 * sigma, (axis, sd)
                        assert abs(mean) < 0.6, (axis, mean)
                    else:
                        assert sd < 0.01 and abs(mean) < 0.01, (axis, sd, mean)

    asyncio.run(main())


@pytest.mark.integration
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_gps_loss_no_fix_no_health_no_arming(autopilot: str) -> None:
    async def main() -> None:
        async with running(2, autopilot=autopilot) as (sitl, (g0, g1)):
            sitl.vehicles[0].faults.gps_lost = True
            t = sitl.sim_time + 0.15  # what was built before the loss has arrived by then
            await sim_wait(sitl, 2.5)
            lost, good = g0.after(GPI, t), g1.after(GPI, t)
            if autopilot == "px4":
                assert not lost  # PX4 sends no position without a fix
            else:  # ArduCopter sends zeros, as before its EKF is up
                assert lost and all(
                    (m.lat, m.lon, m.alt, m.relative_alt) == (0, 0, 0, 0) for m in lost
                )
            assert len(good) > 15 and all(m.lat != 0 and m.lon != 0 for m in good)
            gps = M.MAV_SYS_STATUS_SENSOR_GPS
            st0, st1 = g0.after("SYS_STATUS", t), g1.after("SYS_STATUS", t)
            assert st0 and all(m.onboard_control_sensors_present & gps for m in st0)
            assert all(not m.onboard_control_sensors_health & gps for m in st0)
            assert all(
                not m.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK for m in st0
            )
            assert st1 and all(m.onboard_control_sensors_health & gps for m in st1)
            raw = g0.after("GPS_RAW_INT", t)
            assert raw and all(m.fix_type < M.GPS_FIX_TYPE_3D_FIX for m in raw)
            ack = await g0.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert ack is not None and ack.result != M.MAV_RESULT_ACCEPTED
            assert not sitl.fleet.armed[0]
            ack = await g1.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
            # The fix comes back: position, health and arming too.
            sitl.vehicles[0].faults.gps_lost = False
            t = sitl.sim_time + 0.15
            await sim_wait(sitl, 1.5)
            back = g0.after(GPI, t)
            assert len(back) > 5 and all(m.lat != 0 for m in back)
            ack = await g0.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
            assert sitl.fleet.armed[0]

    asyncio.run(main())


# --- vehicle failures -----------------------------------------------------------------------
@pytest.mark.integration
def test_silent_vehicle_stops_sending_and_responding() -> None:
    async def main() -> None:
        async with running(2) as (sitl, (g0, g1)):
            v = sitl.vehicles[0]
            v.faults.failure = "silent"
            await sim_wait(sitl, 0.3)
            n0, n1, commands = len(g0.datagrams), len(g1.datagrams), v.counters["commands"]
            assert await g0.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=0.3) is None
            await sim_wait(sitl, 3.0)
            assert len(g0.datagrams) == n0
            assert len(g1.datagrams) > n1 + 50
            assert v.counters["commands"] == commands and not sitl.fleet.armed[0]
            v.faults.failure = ""
            ack = await g0.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
            await until(lambda: len(g0.of(GPI, -5)) > 0, 2, "telemetry back")

    asyncio.run(main())


async def take_off(sitl: Sitl, g: Gcs, alt: float) -> None:
    ack = await g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    home_amsl = float(sitl.vehicles[g.index].home[2])
    ack = await g.command(
        M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, home_amsl + alt
    )
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED


@pytest.mark.integration
def test_falls_descends_at_free_fall_rate_to_the_ground() -> None:
    async def main() -> None:
        async with running(2) as (sitl, gcs):
            f = sitl.fleet
            for g in gcs:
                await take_off(sitl, g, 10.0)
            await until(lambda: (-f.pos[:, 2] > 9.8).all(), 10, "take-off to 10 m")
            await sim_wait(sitl, 0.5)
            h0, t0 = float(-f.pos[0, 2]), sitl.sim_time
            n = len(gcs[0].msgs)
            sitl.vehicles[0].faults.failure = "falls"
            peak = [0.0]

            def impact() -> bool:  # the first time it is about to hit the ground
                peak[0] = max(peak[0], float(f.vel[0, 2]))
                return f.pos[0, 2] > -0.7 or not f.in_air[0]

            await until(impact, 5, "impact")
            fall = sitl.sim_time - t0
            expected = math.sqrt(2 * (h0 - 0.7) / GRAVITY)  # 1.37 s from 10 m to 0.7 m
            assert 0.8 * expected < fall < expected + 0.3, (fall, expected)
            assert peak[0] > 0.75 * math.sqrt(2 * GRAVITY * (h0 - 0.7))  # ~13 m/s; descent: 2
            await until(lambda: not f.in_air[0], 2, "on the ground")
            assert f.in_air[1] and -f.pos[1, 2] > 9.5  # the other one hovers on
            vz = [m.vz for m in gcs[0].of(GPI, n)]  # cm/s, down positive
            assert max(vz) > 800, max(vz)

    asyncio.run(main())


@pytest.mark.integration
def test_fallen_vehicle_stays_on_the_ground() -> None:
    async def main() -> None:
        async with running(1) as (sitl, (g,)):
            f = sitl.fleet
            await take_off(sitl, g, 5.0)
            await until(lambda: -f.pos[0, 2] > 4.8, 10, "take-off to 5 m")
            sitl.vehicles[0].faults.failure = "falls"
            await until(lambda: f.pos[0, 2] > -0.3, 5, "impact")
            heights = []
            t = sitl.sim_time + 4.0
            while sitl.sim_time < t:
                heights.append(float(-f.pos[0, 2]))
                await asyncio.sleep(0.003)
            assert max(heights) < 0.3, max(heights)  # no take-off after the crash
            assert not f.armed[0]  # the autopilot disarms after the crash

    asyncio.run(main())


# --- scripted faults ------------------------------------------------------------------------
@pytest.mark.integration
def test_schedule_applies_faults_at_simulated_times() -> None:
    async def main() -> None:
        async with running(2) as (sitl, (g0, g1)):
            t = sitl.sim_time
            sitl.vehicles[0].faults.at(t + 1.0, loss=1.0).at(t + 2.0, reset=True)
            apply_schedule(
                sitl.vehicles,
                [
                    {"t": t + 1.0, "vehicle": 1, "gps_lost": True},
                    {"t": t + 2.0, "vehicle": [1], "gps_lost": False},
                ],
            )
            driver = asyncio.create_task(drive(sitl))
            try:
                await until(lambda: sitl.sim_time >= t + 3.0, 5, "the schedule")
            finally:
                driver.cancel()
            s0 = [m.time_boot_ms / 1000 - t for m in g0.of(GPI)]
            assert not [s for s in s0 if 1.001 <= s < 1.999]  # stamps are whole ms
            assert any(0.5 < s < 1.0 for s in s0) and any(2.0 <= s < 2.5 for s in s0)
            # Vehicle 1 has no valid position (none, or zeros) stamped from a step after
            # 1.0 until 2.0; a GPI built in the step a change lands in may show the old state.
            fixes = [m.time_boot_ms / 1000 - t for m in g1.of(GPI) if m.lat != 0]
            assert not [s for s in fixes if 1.05 <= s < 1.999], fixes
            assert any(0.5 < s < 1.0 for s in fixes) and any(2.0 <= s < 2.5 for s in fixes)
            zeros = [m.time_boot_ms / 1000 - t for m in g1.of(GPI) if m.lat == 0]
            assert not [s for s in zeros if 0 <= s < 0.99 or s >= 2.05], zeros
            assert not sitl.vehicles[0].faults.schedule and sitl.vehicles[0].faults.loss == 0

    asyncio.run(main())


def test_faults_validate_and_schedule_without_a_server() -> None:
    f = Faults()
    with pytest.raises(ValueError):
        f.failure = "crashes"
    with pytest.raises(ValueError):
        f.loss = 1.5
    with pytest.raises(ValueError):
        f.at(1.0, speed=3)
    with pytest.raises(ValueError):
        f.at(1.0, latency=-1)
    f.at(2.0, failure="silent").at(1.0, loss=0.2).at(3.0, reset=True, gps_noise=1.0)
    assert [s[0] for s in f.schedule] == [1.0, 2.0, 3.0]
    assert not f.link_down(0.5) and f.loss == 0.0
    assert not f.link_down(1.0) and f.loss == 0.2
    assert f.link_down(2.5)
    assert not f.link_down(3.0) and f.loss == 0.0 and f.gps_noise == 1.0 and f.failure == ""
    f.cut(5.0, 6.0)
    assert f.link_down(5.5) and not f.link_down(6.0)
    f.clear()
    assert f == Faults()

"""The stand-in's SiK radio (``SitlConfig.radio``, docs/sitl.md "A SiK radio"): real UDP
on 127.0.0.1 against the real stand-in, on simulated time."""

from __future__ import annotations

import argparse
import asyncio

import pytest
from pymavlink.dialects.v20 import common as mavlink
from sitl_client import Harness, run_sitl

from swarmctl.mission.flight import SitlSpec
from swarmctl_sitl.cli import add_arguments, config_from_args
from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.radio import (
    MAX_PACKET,
    RADIO_COMPID,
    RADIO_SYSID,
    SERIAL_BUFFER,
    Direction,
    End,
    RadioConfig,
    _Frame,
)
from swarmctl_sitl.server import Sitl

M = mavlink
pytestmark = pytest.mark.integration


def run(coro) -> None:
    asyncio.run(coro)


def _bytes_from_vehicles(h: Harness, since: int) -> int:
    return sum(
        len(m.get_msgbuf()) for _a, m in h.client.inbox[since:] if m.get_srcSystem() != RADIO_SYSID
    )


async def _downlink_rate(h: Harness, seconds: float) -> float:
    """Bytes per simulated second the client received from the vehicles."""
    await h.sleep(3.0)  # booted, streaming, the buffer filled
    mark, t0 = h.mark(), h.t
    await h.sleep(seconds)
    return _bytes_from_vehicles(h, mark) / (h.t - t0)


# --- the budget -----------------------------------------------------------------------


def test_budget_from_the_air_rate() -> None:
    """~90 % of the air rate in one direction, ECC halves it (PX4 #1206's worked
    64 kbit/s + ECC case gives ~16 kbit/s per direction when both are busy)."""
    assert RadioConfig(64).bytes_per_second == pytest.approx(7200)
    assert RadioConfig(64, ecc=True).bytes_per_second == pytest.approx(3600)
    both_busy_kbps = RadioConfig(64, ecc=True).bytes_per_second / 2 * 8 / 1000
    assert 14 <= both_busy_kbps <= 16
    assert SitlConfig().radio is None and not Sitl(SitlConfig(count=1)).radios  # off


def test_downlink_is_capped_at_the_budget_and_drops_at_the_tail() -> None:
    """Four PX4s stream ~5 kB/s; an 8 kbit/s radio carries 900 B/s of it, no more."""
    radio = RadioConfig(air_kbps=8)

    async def main() -> None:
        async with run_sitl("px4", count=4, speedup=1.0, layout="shared", radio=radio) as h:
            rate = await _downlink_rate(h, 10.0)
            budget = radio.bytes_per_second
            assert 0.95 * budget <= rate <= budget + MAX_PACKET / 10.0
            end = h.sitl.radios[0].ends[Direction.DOWN]
            assert end.counters.dropped > 0  # the buffer filled: what did not fit went
            assert end.queued <= SERIAL_BUFFER

    run(main())


def test_a_full_buffer_drops_the_newest_frame() -> None:
    """Tail drop: what is buffered stays, in order; a frame that does not fit is lost."""
    end = End()
    sent: list[int] = []
    for k in range(40):  # 40 x 60 B = 2400 B > 2048 B
        end.offer(_Frame(60, 60, lambda k=k: sent.append(k)))
    assert end.queued == 34 * 60 and end.counters.dropped == 6
    for frame in end.transmit(end.queued):
        frame.deliver()
    assert sent == list(range(34))
    assert end.free_percent() == 100


def test_shared_radio_versus_one_per_vehicle() -> None:
    """One radio for four vehicles carries one budget; four radios carry four."""

    async def rate(shared: bool) -> float:
        radio = RadioConfig(air_kbps=8, shared=shared)
        async with run_sitl("px4", count=4, speedup=1.0, layout="shared", radio=radio) as h:
            assert len(h.sitl.radios) == (1 if shared else 4)
            return await _downlink_rate(h, 6.0)

    async def main() -> None:
        budget = RadioConfig(air_kbps=8).bytes_per_second
        shared, own = await rate(True), await rate(False)
        assert shared <= budget + MAX_PACKET / 6.0
        assert own > 3.5 * budget

    run(main())


# --- the transmit window --------------------------------------------------------------


async def _command_latencies(h: Harness, n: int) -> list[float]:
    """Simulated seconds from sending a COMMAND_LONG to the vehicle acting on it."""
    loop = asyncio.get_running_loop()
    v = h.vehicle(1)
    out = []
    for k in range(n):
        before = v.counters["commands"]
        t0 = loop.time()
        h.send(M.MAVLink_command_long_message(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0))
        while v.counters["commands"] == before:
            await asyncio.sleep(0.001)
        out.append(loop.time() - t0)
        await asyncio.sleep(0.037 * (k % 4) + 0.05)  # different phases of the windows
    return out


def test_uplink_waits_for_its_window_while_the_downlink_is_busy() -> None:
    radio = RadioConfig(air_kbps=8, max_window_ms=131)
    air = 45 / radio.bytes_per_second  # one COMMAND_LONG frame

    async def main() -> None:
        async with run_sitl("px4", count=4, speedup=1.0, layout="shared", radio=radio) as h:
            await h.sleep(3.0)  # the downlink is saturated
            lat = await _command_latencies(h, 12)
        assert max(lat) > 0.06  # it waited for a window of the other direction
        assert all(x <= 0.131 + air + 0.003 for x in lat)

    run(main())


def test_uplink_goes_at_once_when_the_air_is_free() -> None:
    """ArduCopter streams nothing unasked but a 1 Hz HEARTBEAT: the air is free."""
    radio = RadioConfig(air_kbps=8)
    air = 45 / radio.bytes_per_second

    async def main() -> None:
        async with run_sitl("ardupilot", count=1, speedup=1.0, radio=radio) as h:
            await h.sleep(1.5)
            lat = await _command_latencies(h, 8)
        assert all(x <= 2 * air + 0.01 for x in lat)

    run(main())


# --- RADIO_STATUS ---------------------------------------------------------------------


def _heartbeat() -> mavlink.MAVLink_message:
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)


def _statuses(h: Harness, since: int = 0) -> list[mavlink.MAVLink_message]:
    return [m for _a, m in h.client.inbox[since:] if m.get_type() == "RADIO_STATUS"]


def test_radio_status_once_per_ground_station_heartbeat() -> None:
    async def main() -> None:
        async with run_sitl("ardupilot", count=1, speedup=1.0, radio=RadioConfig()) as h:
            await h.sleep(1.0)
            assert not _statuses(h)  # no heartbeat seen, no report
            for _ in range(5):
                h.send(_heartbeat())
                await h.sleep(1.0)
            got = _statuses(h)
            assert len(got) == 5
            assert all(
                (m.get_srcSystem(), m.get_srcComponent()) == (RADIO_SYSID, RADIO_COMPID)
                for m in got
            )
            assert all(m.txbuf == 100 and m.rxerrors == 0 and m.fixed == 0 for m in got)

    run(main())


def test_radio_status_txbuf_falls_under_a_burst() -> None:
    """txbuf is the free part of the ground radio's buffer (MAVLink: "remaining free
    transmitter buffer space"): a burst behind a heartbeat fills it."""

    async def main() -> None:
        async with run_sitl("ardupilot", count=1, speedup=1.0, radio=RadioConfig(8)) as h:
            await h.sleep(1.0)
            mark = h.mark()
            h.send(_heartbeat())
            for _ in range(80):  # a parameter download's worth of requests
                h.send(M.MAVLink_param_request_read_message(1, 1, b"SYSID_MYGCS", -1))
            await h.sleep(3.0)
            (status,) = _statuses(h, mark)
            assert status.txbuf < 20
            dropped = h.sitl.radios[0].ends[Direction.UP].counters.dropped
            assert dropped > 0  # 80 frames of 33 B do not fit in 2048 B
            await h.sleep(4.0)  # the burst and its replies share the air: ~5 s
            h.send(_heartbeat())
            await h.sleep(1.0)
            _first, second = _statuses(h, mark)
            assert second.txbuf == 100  # drained

    run(main())


# --- configuration --------------------------------------------------------------------


def test_radio_from_the_command_line_and_the_mission() -> None:
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert config_from_args(p.parse_args([])).radio is None
    a = p.parse_args(["--radio", "64", "--radio-ecc", "--radio-per-vehicle"])
    assert config_from_args(a).radio == RadioConfig(64, ecc=True, max_window_ms=131, shared=False)
    assert SitlSpec().standin_options()["radio"] is None
    opts = SitlSpec(radio={"air_kbps": 64, "ecc": True}).standin_options()
    assert SitlConfig(count=2, **opts).radio == RadioConfig(64, ecc=True)

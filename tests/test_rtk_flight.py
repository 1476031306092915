"""RTK corrections through the bridge to a four-vehicle swarm, end to end.

A TCP server on 127.0.0.1 streams a generated RTCM 3 stream (1005 + three MSM4 per
epoch, two of them over 180 bytes, so fragmented); the flight's ``RtkInterface`` reads
it, checks and fragments every frame and broadcasts them; the bundled stand-in
reassembles them. What the test sees is what the vehicles send (``port.tap``): every
vehicle's GPS_RAW_INT goes to fix type 6; when the server goes away an ``rtk`` event
says the source is lost, every fix falls back to 3, and the flight itself goes on to
its end.
"""

from __future__ import annotations

import asyncio

import pytest
from make_rtcm import epoch
from pymavlink.dialects.v20 import common as mavlink
from test_fly import mission

from swarmctl import timebase
from swarmctl.fly.flight import Flight, Outcome
from swarmctl.mission.rtk import RtkSpec
from swarmctl.rtk.interface import RtkInterface
from swarmctl.standin import BundledStandIn
from swarmctl_sitl.rtk import FRESH_FOR

pytestmark = pytest.mark.integration

M = mavlink
RTK_FIXED, FIX_3D = M.GPS_FIX_TYPE_RTK_FIXED, M.GPS_FIX_TYPE_3D_FIX
SPEEDUP = 10.0
GPS_RAW_INT = M.MAVLINK_MSG_ID_GPS_RAW_INT.to_bytes(3, "little")


class Base:
    """A base station's TCP stream: one epoch per second of vehicle time."""

    def __init__(self) -> None:
        self.writers: list[asyncio.StreamWriter] = []
        self.server: asyncio.Server | None = None
        self.sent = 0

    async def serve(self, reader, writer) -> None:
        self.writers.append(writer)
        k = 0
        try:
            while True:
                writer.write(b"".join(epoch(k)))
                self.sent += 1
                await writer.drain()
                k += 1
                await asyncio.sleep(1.0 / SPEEDUP)
        except (ConnectionError, asyncio.CancelledError):
            pass

    async def start(self) -> int:
        self.server = await asyncio.start_server(self.serve, "127.0.0.1", 0)
        return self.server.sockets[0].getsockname()[1]

    async def stop(self) -> None:
        """The base goes away: no more connections, the open one closed."""
        self.server.close()
        for w in self.writers:
            w.close()
        await self.server.wait_closed()


class Fixes:
    """Every GPS_RAW_INT the vehicles send: (loop time, sysid, fix type)."""

    def __init__(self) -> None:
        self.seen: list[tuple[float, int, int]] = []
        self.mav = M.MAVLink(None)

    def __call__(self, network: str, frame: bytes) -> None:
        if frame[0] == 0xFD and frame[7:10] == GPS_RAW_INT:
            m = self.mav.decode(bytearray(frame))
            self.seen.append((timebase.now(), m.get_srcSystem(), m.fix_type))

    def latest(self, since: float = 0.0) -> dict[int, int]:
        out: dict[int, int] = {}
        for t, s, fix in self.seen:
            if t >= since:
                out[s] = fix
        return out


def test_corrections_give_every_vehicle_an_rtk_fix_and_a_lost_base_is_an_event(tmp_path):
    # The quickest flight that still forms and flies: a short leg, a short hold.
    m = mission(
        leader={"waypoints": [[10, 0]], "speed": 2.0},
        obstacles=[],
        flight={"hold_at_end": 0.5},
        sitl={"speedup": SPEEDUP},
    )
    base = Base()
    fixes = Fixes()
    seen: dict = {}

    async def main():
        port = await base.start()
        # The base sends 1 Hz of vehicle time, 10 Hz of wall time: the limit (wall
        # bytes/s) scaled alike, so that only the reassembly decides what arrives.
        spec = RtkSpec(
            source=f"tcp:127.0.0.1:{port}",
            stale_after=0.5,
            reconnect_min=0.2,
            rate_limit=2000.0 * SPEEDUP,
        )
        flight = Flight(m, out_dir=tmp_path, standin=BundledStandIn.of(m))
        rtk = RtkInterface(flight.port, spec)
        flight.plug(rtk)
        flight.port.tap(fixes)
        run = asyncio.create_task(flight.run())

        async def watch() -> None:
            loop = asyncio.get_running_loop()
            end = loop.time() + 20
            while not (len(fixes.latest()) == 4 and set(fixes.latest().values()) == {RTK_FIXED}):
                assert loop.time() < end, f"no RTK fix on every vehicle: {fixes.latest()}"
                assert not run.done(), "the flight ended before every vehicle had RTK"
                await asyncio.sleep(0.02)
            seen["fixed"] = timebase.now()
            # What the views show (reported once a second): fresh corrections.
            while flight.status.interfaces.get("rtk", {}).get("state") != "fresh":
                assert loop.time() < end, flight.status.interfaces.get("rtk")
                await asyncio.sleep(0.02)
            seen["status"] = dict(flight.status.interfaces["rtk"])
            seen["now"] = rtk.figures()
            await base.stop()
            seen["stopped"] = timebase.now()
            # The fix holds FRESH_FOR vehicle seconds, then every vehicle is back to 3D.
            while not (
                len(fixes.latest(seen["stopped"])) == 4
                and set(fixes.latest(seen["stopped"] + FRESH_FOR / SPEEDUP).values()) == {FIX_3D}
            ):
                assert loop.time() < end, f"no fall back to 3D: {fixes.latest(seen['stopped'])}"
                await asyncio.sleep(0.02)
            seen["fallback"] = timebase.now()
            seen["phase"] = flight.status.phase

        watcher = asyncio.create_task(watch())
        result = await asyncio.wait_for(run, 60)
        if not watcher.done():
            watcher.cancel()
            t = [(round(t, 2), s, f) for t, s, f in fixes.seen]
            raise AssertionError(f"the flight ended first: {seen} {t}")
        watcher.result()  # its assertion, if it failed
        return result, flight

    result, flight = asyncio.run(main())

    # The flight did not notice: it formed, flew and landed.
    assert result.outcome == Outcome.DONE and result.landed, [e.kind for e in result.events]
    assert seen["phase"] != "done", "the fall back came after the flight"
    # Every vehicle had RTK fixed while the base streamed, and plain 3D after.
    assert {s for _, s, fix in fixes.seen if fix == RTK_FIXED} == {1, 2, 3, 4}
    after = [fix for t, _, fix in fixes.seen if t > seen["fallback"]]
    assert after and RTK_FIXED not in after
    # The figures the views show: fresh, fragmented (1074 and 1094 are over 180 bytes).
    st = seen["status"]
    assert st["state"] == "fresh" and st["connected"] and st["age"] < 1.0
    assert st["rate"] > 0 and st["messages"] >= 8 and st["bad"] == 0
    assert st["fragments"] > st["sent"] > 0 and st["dropped"] == 0
    assert (seen["now"]["rtk_fixed"], seen["now"]["vehicles"]) == (4, 4)
    # The lost base is an event (warning), not an error, and the source kept trying.
    rtk = [e for e in result.events if e.kind == "rtk"]
    states = [e.data.get("state") for e in rtk]
    assert states[:2] in (["connected", "fresh"], ["fresh", "connected"])
    lost = [e for e in rtk if e.data.get("state") == "lost"]
    assert lost and lost[0].level == "warning"
    assert "closed by the other end" in lost[0].message or "no good frame" in lost[0].message
    assert "unreachable" in states[states.index("lost") :]  # reconnects refused, told
    assert not [e for e in result.events if e.level == "error"]
    final = flight.status.interfaces["rtk"]
    assert final["state"] == "lost" and not final["connected"]
    assert (final["rtk_fixed"], final["vehicles"]) == (0, 4)

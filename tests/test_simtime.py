"""Simulated time (``swarmctl.simtime``): the clock moves only when every task waits.

The loop's own rules are checked with timers and real loopback sockets; the flight
tests (``test_fly*.py``) run on it through ``conftest.py``. The last test flies the
same seeded mission twice and asks for the same figures.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from pathlib import Path

import pytest

from swarmctl import simtime, timebase


def test_the_clock_stands_still_while_code_runs_and_jumps_to_the_next_timer() -> None:
    async def main() -> tuple[float, float, float]:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        time.sleep(0.05)  # work of this process: no simulated time passes
        busy = loop.time() - t0
        await asyncio.sleep(3600.0)  # an hour of nothing to do: no wall passes
        slept = loop.time() - t0
        return busy, slept, timebase.now() - t0

    wall = time.monotonic()
    busy, slept, now = simtime.run(main())
    assert busy == 0.0
    assert slept == pytest.approx(3600.0, abs=1e-6)
    assert now == slept  # the flight path's clock is the loop's
    assert time.monotonic() - wall < 5.0  # an hour of sleep took no hour


def test_timers_fire_in_order_at_their_times() -> None:
    async def main() -> list[tuple[str, float]]:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        seen: list[tuple[str, float]] = []

        async def at(name: str, delay: float) -> None:
            await asyncio.sleep(delay)
            seen.append((name, round(loop.time() - t0, 9)))

        await asyncio.gather(at("c", 0.3), at("a", 0.1), at("b", 0.2), at("d", 0.3))
        return seen

    assert simtime.run(main()) == [("a", 0.1), ("b", 0.2), ("c", 0.3), ("d", 0.3)]


def test_a_sleep_of_less_than_the_clocks_spacing_still_moves_the_clock() -> None:
    """A task that sleeps "the rest" of an interval until the clock has passed it must
    not be woken at once, forever, when the rest is below the float spacing of the
    loop's clock (``now + 1e-13`` is ``now``): the control loop does this when its
    mission clock, finer than the loop's, leaves it 1e-13 s short."""

    async def main() -> int:
        loop = asyncio.get_running_loop()
        start = loop.time()
        assert start + 1e-13 == start  # the rest rounds to nothing on this clock
        turns = 0
        while loop.time() == start:
            await asyncio.sleep(1e-13)
            turns += 1
            assert turns < 10, "livelock: the clock did not move"
        return turns

    assert simtime.run(main()) == 1


def test_a_datagram_between_two_of_the_loops_sockets_arrives_before_time_moves() -> None:
    """Loopback UDP is in the receiver's queue when ``sendto`` returns: a reply is
    handled at the simulated instant it was sent, not after the next timer."""

    class Echo(asyncio.DatagramProtocol):
        def connection_made(self, transport) -> None:
            self.transport = transport

        def datagram_received(self, data: bytes, addr) -> None:
            self.transport.sendto(data, addr)

    class Client(asyncio.DatagramProtocol):
        def __init__(self) -> None:
            self.got: list[float] = []

        def datagram_received(self, data: bytes, addr) -> None:
            self.got.append(asyncio.get_running_loop().time())

    async def main() -> tuple[float, list[float]]:
        loop = asyncio.get_running_loop()
        echo_t, _ = await loop.create_datagram_endpoint(Echo, local_addr=("127.0.0.1", 0))
        client = Client()
        ct, _ = await loop.create_datagram_endpoint(lambda: client, local_addr=("127.0.0.1", 0))
        try:
            sent = loop.time()
            ct.sendto(b"x" * 64, echo_t.get_extra_info("sockname"))
            await asyncio.sleep(1.0)  # a timer one simulated second away
            return sent, client.got
        finally:
            ct.close()
            echo_t.close()

    sent, got = simtime.run(main())
    assert got == [sent]


def test_with_pace_an_idle_wait_takes_its_share_of_the_wall() -> None:
    async def main() -> float:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        await asyncio.sleep(2.0)
        return loop.time() - t0

    wall = time.monotonic()
    slept = simtime.run(main(), pace=10.0)
    took = time.monotonic() - wall
    assert slept == pytest.approx(2.0, abs=1e-6)
    assert took >= 0.2 * 0.9  # 2 s at 10 x: at least 0.2 s of wall (never faster)


def test_a_wait_for_the_outside_only_waits_for_real() -> None:
    """With no timer at all, only another process (here a thread's socket) can wake
    the loop: it blocks for real instead of spinning or jumping."""

    async def main() -> bytes:
        loop = asyncio.get_running_loop()
        a, b = socket.socketpair()
        a.setblocking(False)
        got: asyncio.Future[bytes] = loop.create_future()
        loop.add_reader(a, lambda: got.set_result(a.recv(16)))
        threading.Timer(0.1, lambda: b.send(b"hello")).start()
        try:
            return await got
        finally:
            loop.remove_reader(a)
            a.close()
            b.close()

    assert simtime.run(main()) == b"hello"


def test_pace_must_be_positive() -> None:
    with pytest.raises(ValueError, match="pace must be > 0"):
        simtime.SimulatedTimeLoop(pace=0.0)


@pytest.mark.integration
def test_the_same_seeded_flight_twice_gives_the_same_figures(tmp_path: Path) -> None:
    """The README's promise of simulated time: same seed, same flight, on any machine."""
    from test_fly import fly, mission

    m = mission(sitl={"seed": 7, "faults": {"loss": 0.05}})
    figures = []
    for k in range(2):
        result, _flight, _truth = fly(m, tmp_path / f"run{k}")
        assert result.outcome.value == "done", [e.kind for e in result.events]
        tr = result.tracking.phases["trajectory"]
        p50, p95 = (round(tr.percentile(q), 3) for q in (50, 95))
        figures.append((tr.samples, p50, p95, round(tr.max, 3), result.ticks))
    assert figures[0] == figures[1]

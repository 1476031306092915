"""The bridge's link layer and dialects against the bundled SITL, over real UDP."""

from __future__ import annotations

import asyncio
import contextlib
import os
from collections.abc import AsyncIterator

import numpy as np
import pytest
from udp_ports import free_udp_base

from swarmctl import timebase
from swarmctl.link.channel import Channel
from swarmctl.link.connection import Connection
from swarmctl.link.endpoint import Endpoint
from swarmctl.link.errors import CommandTimeout, DuplicateSystemId, EndpointError
from swarmctl.link.vehicle import Vehicle
from swarmctl_sitl.config import SitlConfig
from swarmctl_sitl.server import Sitl

SPEEDUP = 5.0


def _sitl(autopilot: str, port: int, count: int = 2, **kw) -> Sitl:
    return Sitl(
        SitlConfig(
            count=count,
            autopilot=autopilot,
            layout="shared",
            shared_port=port,
            speedup=SPEEDUP,
            ready_after=0.5,
            **kw,
        )
    )


@pytest.mark.integration
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_fly_two_vehicles_on_one_shared_link(autopilot: str) -> None:
    async def main() -> None:
        port = free_udp_base(1)
        async with (
            Connection(Endpoint.parse(f"udpin:127.0.0.1:{port}")) as link,
            # About the shared link, not the response: the plant's exact velocity.
            _sitl(autopilot, port, dynamics_model="plant") as sitl,
        ):
            channels = await link.vehicles(2)
            vehicles = [Vehicle(ch) for ch in channels]
            assert [v.sysid for v in vehicles] == [1, 2]
            assert {v.dialect.name for v in vehicles} == {autopilot}
            for v in vehicles:
                await v.request_streams()
            await asyncio.gather(*(v.wait_ready(10.0) for v in vehicles))
            await asyncio.gather(*(v.takeoff(5.0) for v in vehicles))
            assert all(v.armed for v in vehicles)
            assert (-sitl.fleet.pos[:, 2] > 4.4).all()
            await asyncio.gather(*(v.start_velocity_control() for v in vehicles))
            start = sitl.fleet.pos.copy()
            t0 = sitl.sim_time
            # Vehicle 1 flies north, vehicle 2 east, for about 3 simulated seconds.
            vehicles[0].send_velocity(2.0, 0.0, 0.0)
            vehicles[1].send_velocity(0.0, 2.0, 0.0)
            while sitl.sim_time - t0 < 3.0:
                await asyncio.sleep(0.01)
            moved = sitl.fleet.pos - start
            assert moved[0, 0] > 4.0 and abs(moved[0, 1]) < 0.5
            assert moved[1, 1] > 4.0 and abs(moved[1, 0]) < 0.5
            await asyncio.gather(*(v.hold() for v in vehicles))
            await asyncio.gather(*(v.land() for v in vehicles))
            await asyncio.gather(*(v.wait_disarmed(30.0) for v in vehicles))
            assert not sitl.fleet.in_air.any() and not sitl.fleet.armed.any()
            assert link.counters.garbage == 0

    asyncio.run(main())


@pytest.mark.integration
def test_duplicate_system_ids_are_detected_and_refused() -> None:
    async def main() -> None:
        port = free_udp_base(1)
        async with (
            Connection(Endpoint.parse(f"udpin:127.0.0.1:{port}")) as link,
            _sitl("px4", port, count=1),
            _sitl("px4", port, count=1),
        ):
            (ch,) = await link.vehicles(1)
            await asyncio.sleep(2.5 / SPEEDUP * 2)  # a few heartbeats from both
            assert 1 in link.conflicts
            with pytest.raises(DuplicateSystemId, match="system id 1 is used by two vehicles"):
                await Vehicle(ch).arm()

    asyncio.run(main())


@pytest.mark.integration
def test_garbage_is_counted_and_dropped() -> None:
    async def main() -> None:
        port = free_udp_base(1)
        async with (
            Connection(Endpoint.parse(f"udpin:127.0.0.1:{port}")) as link,
            _sitl("px4", port, count=1),
        ):
            (ch,) = await link.vehicles(1)
            loop = asyncio.get_running_loop()
            tr, _ = await loop.create_datagram_endpoint(
                asyncio.DatagramProtocol, remote_addr=("127.0.0.1", port)
            )
            rng = np.random.default_rng(1)
            for _ in range(20):
                tr.sendto(rng.integers(0, 256, 64, dtype=np.uint8).tobytes())
            tr.sendto(b"\xfd\x09\x00\x00")  # a truncated frame
            tr.close()
            await asyncio.sleep(0.2)
            assert link.counters.garbage > 0
            v = Vehicle(ch)  # the link still works
            await v.request_streams()
            await v.wait_ready(10.0)
            await v.arm()

    asyncio.run(main())


@pytest.mark.integration
def test_signed_link_flies_and_an_unsigned_one_is_ignored() -> None:
    async def main() -> None:
        key = os.urandom(32)
        port = free_udp_base(1)
        async with _sitl("px4", port, count=1, signing_key=key) as sitl:
            async with Connection(
                Endpoint.parse(f"udpin:127.0.0.1:{port}"), signing_key=key
            ) as link:
                (ch,) = await link.vehicles(1)
                v = Vehicle(ch)
                await v.request_streams()
                await v.wait_ready(10.0)
                await v.arm()
            assert sitl.fleet.armed[0]
            port2 = free_udp_base(1)
        async with (
            _sitl("px4", port2, count=1, signing_key=key) as sitl,
            Connection(Endpoint.parse(f"udpin:127.0.0.1:{port2}")) as plain,
        ):
            # Without the key we can read its (signed) telemetry, but it ignores our commands.
            (ch,) = await plain.vehicles(1)
            with pytest.raises(CommandTimeout):
                await Vehicle(ch).command(400, 1, what="unsigned arm", retries=2)
            assert sitl.counters()["rejected_signature"] >= 2
            assert not sitl.fleet.armed[0]

    asyncio.run(main())


@contextlib.asynccontextmanager
async def _one_px4() -> AsyncIterator[tuple[Sitl, Channel, Vehicle]]:
    """One PX4 stand-in vehicle on a link, its channel, and a Vehicle on the vehicles'
    clock rate (vehicle seconds per wall second), as a flight sets it."""
    port = free_udp_base(1)
    async with (
        Connection(Endpoint.parse(f"udpin:127.0.0.1:{port}")) as link,
        _sitl("px4", port, count=1) as sitl,
    ):
        (ch,) = await link.vehicles(1)
        v = Vehicle(ch)
        v.streamer.rate = SPEEDUP
        yield sitl, ch, v


@pytest.mark.integration
def test_commands_time_out_clearly_when_the_vehicle_stops_answering() -> None:
    async def main() -> None:
        async with _one_px4() as (sitl, _ch, v):
            sitl.vehicles[0].faults.failure = "silent"
            start = timebase.now()
            with pytest.raises(
                CommandTimeout, match="no COMMAND_ACK from vehicle 1 after 12 tries"
            ):
                await v.arm()
            # 12 tries of 0.5 s of vehicle time each: 6 s of the vehicle's clock, not the wall's.
            assert timebase.now() - start < 12 * max(0.5 / SPEEDUP, 0.05) + 1.0

    asyncio.run(main())


@pytest.mark.integration
def test_a_take_off_after_an_auto_disarm_arms_again_and_climbs() -> None:
    """PX4 disarms an arm that no take-off followed within COM_DISARM_PRFLT (10 s): when
    the link eats the take-off command until then, ``takeoff`` arms again and climbs."""

    async def main() -> None:
        async with _one_px4() as (sitl, ch, v):
            await v.request_streams()
            await v.wait_ready(10.0)
            await v.arm()
            sv = sitl.vehicles[0]
            armed_at = sv.armed_at
            # The take-off's first tries are lost until 0.3 s after the auto-disarm.
            sv.faults.cuts = [(armed_at + 5.0, armed_at + 10.3)]
            while sitl.sim_time < armed_at + 5.2:
                await asyncio.sleep(0.01)
            await v.takeoff(3.0, timeout=10.0)
            assert v.relative_altitude >= 2.7 and v.armed and -sitl.fleet.pos[0, 2] > 2.5
            # Armed twice (the auto-disarm's own STATUSTEXT went out during the cut).
            texts = [text for _sev, text, _wall in ch.telemetry.texts]
            assert texts.count("Armed by external command") == 2

    asyncio.run(main())


@pytest.mark.parametrize("text", ["udp:1.2.3.4:5", "udpin:host", "udpout:h:port", "udpin:h:70000"])
def test_bad_endpoints_are_named(text: str) -> None:
    with pytest.raises(EndpointError, match=text.split(":")[0]):
        Endpoint.parse(text)


@pytest.mark.integration
def test_positions_of_all_vehicles_share_one_ned_frame() -> None:
    from swarmctl.link.frames import SharedFrame

    async def main() -> None:
        port = free_udp_base(1)
        async with (
            Connection(Endpoint.parse(f"udpin:127.0.0.1:{port}")) as link,
            _sitl("ardupilot", port, count=4) as sitl,
        ):
            vehicles = [Vehicle(ch) for ch in await link.vehicles(4)]
            for v in vehicles:
                await v.request_streams()
            await asyncio.gather(*(v.wait_ready(10.0) for v in vehicles))
            frame = SharedFrame.at_home(vehicles[0].telemetry.home)
            await asyncio.sleep(0.2)
            pos = np.array([frame.to_ned(*v.telemetry.geodetic) for v in vehicles])
            # Homes on a 2 × 2 grid 3 m apart (vehicle k: north 3·(k // 2), east 3·(k % 2)),
            # each vehicle's own local origin at its home: the shared frame puts them apart.
            expected = np.array([[0, 0, 0], [0, 3, 0], [3, 0, 0], [3, 3, 0]], dtype=float)
            np.testing.assert_allclose(pos, expected + sitl.fleet.pos, atol=0.02)
            back = frame.to_geodetic(pos)
            np.testing.assert_allclose(
                frame.to_ned(back[:, 0], back[:, 1], back[:, 2]), pos, atol=1e-6
            )

    asyncio.run(main())

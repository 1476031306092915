"""Forwarding's decisions (pure) and its ground-station endpoints (real sockets)."""

from __future__ import annotations

import asyncio

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from swarmctl.gcs.peers import TcpServerPeer, UdpPeer
from swarmctl.gcs.routing import FORWARD_LINK_ID, GCS_LINK_ID, NetworkLinks, Router
from swarmctl.link import codec
from swarmctl.link.endpoint import Endpoint
from swarmctl.mission.gcs import GcsSpec, parse_gcs_endpoint

NET_KEY = bytes(range(32))
GCS_KEY = bytes(32 * [0x5A])


def frame_of(msg: M.MAVLink_message, sysid: int = 255, key: bytes | None = None) -> tuple:
    mav = M.MAVLink(None, sysid, M.MAV_COMP_ID_MISSIONPLANNER)
    if key is not None:
        mav.signing.secret_key, mav.signing.link_id, mav.signing.sign_outgoing = key, 0, True
    frame = codec.pack(msg, mav)
    return frame, M.MAVLink(None, 0, 0).decode(bytearray(frame))


def param_read(target: int) -> M.MAVLink_message:
    return M.MAVLink_param_request_read_message(target, 1, b"MAV_SYS_ID", -1)


def heartbeat() -> M.MAVLink_message:
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)


def setpoint(target: int) -> M.MAVLink_message:
    return M.MAVLink_set_position_target_local_ned_message(
        0, target, 1, M.MAV_FRAME_LOCAL_NED, 0xFC7, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0
    )


def nets(key: bytes | None = None, commanded=frozenset()) -> list[NetworkLinks]:
    return [
        NetworkLinks("a", key, frozenset({1, 2, 3}), frozenset(commanded)),
        NetworkLinks("b", None, frozenset({1, 2}), frozenset()),
    ]


def test_a_frame_goes_to_the_vehicles_it_addresses_on_every_network_that_has_them() -> None:
    r = Router()
    sends = r.from_gcs(*frame_of(param_read(3)), nets())
    assert [(s.network, s.target) for s in sends] == [("a", 3)]
    sends = r.from_gcs(*frame_of(param_read(2)), nets())
    assert [(s.network, s.target) for s in sends] == [("a", 2), ("b", 2)]
    # No target (a heartbeat) or target 0: every vehicle of every network.
    sends = r.from_gcs(*frame_of(heartbeat()), nets())
    assert [(s.network, s.target) for s in sends] == [("a", None), ("b", None)]
    assert r.from_gcs(*frame_of(param_read(9)), nets()) == []
    c = r.counters
    assert (c.from_gcs, c.routed, c.no_route) == (4, 3, 1)


def test_an_unsigned_ground_station_reaches_a_signed_network_only_when_allowed() -> None:
    frame, m = frame_of(param_read(2))
    strict = Router(allow_unsigned=False)
    sends = strict.from_gcs(frame, m, nets(NET_KEY))
    # Only the unsigned network b gets it; a's vehicles never see an unsigned frame.
    assert [s.network for s in sends] == ["b"] and sends[0].frame == frame
    assert strict.from_gcs(*frame_of(param_read(3)), nets(NET_KEY)) == []
    assert strict.counters.refused_unsigned == 1
    loose = Router(allow_unsigned=True)
    (to_a, to_b) = loose.from_gcs(frame, m, nets(NET_KEY))
    # Re-signed with the network's key on a link id of its own, the payload untouched.
    assert codec.verify(to_a.frame, NET_KEY, codec.SigningState()) is None
    assert codec.stream_of(to_a.frame) == (FORWARD_LINK_ID, 255, M.MAV_COMP_ID_MISSIONPLANNER)
    assert codec.unsigned(to_a.frame) == frame and to_b.frame == frame
    # Its clock goes forward: two forwarded frames are never a replay of each other.
    again = loose.from_gcs(frame, m, nets(NET_KEY))[0].frame
    state = codec.SigningState()
    assert codec.verify(to_a.frame, NET_KEY, state) is None
    assert codec.verify(again, NET_KEY, state) is None


def test_with_a_key_the_ground_stations_frames_must_carry_it() -> None:
    r = Router(gcs_key=GCS_KEY)
    assert r.from_gcs(*frame_of(param_read(2)), nets(NET_KEY)) == []  # unsigned
    assert r.from_gcs(*frame_of(param_read(2), key=bytes(32)), nets(NET_KEY)) == []  # other key
    frame, m = frame_of(param_read(2), key=GCS_KEY)
    forged = frame[:-1] + bytes([frame[-1] ^ 1])
    assert r.from_gcs(forged, m, nets(NET_KEY)) == []
    sends = r.from_gcs(frame, m, nets(NET_KEY))
    assert [s.network for s in sends] == ["a", "b"]  # verified: re-signed for a, stripped for b
    assert codec.verify(sends[0].frame, NET_KEY, codec.SigningState()) is None
    assert not sends[1].frame[2] & codec.SIGNED
    assert r.from_gcs(frame, m, nets(NET_KEY)) == []  # the same frame again: a replay
    assert r.counters.rejected_signature == 4 and r.counters.routed == 1


def test_to_the_ground_stations_frames_are_passed_or_re_signed_with_their_key() -> None:
    vehicle_frame, _ = frame_of(param_read(0), sysid=1, key=NET_KEY)
    assert Router().to_gcs(vehicle_frame) == vehicle_frame
    out = Router(gcs_key=GCS_KEY).to_gcs(vehicle_frame)
    assert codec.verify(out, GCS_KEY, codec.SigningState()) is None
    assert codec.stream_of(out)[0] == GCS_LINK_ID
    assert codec.verify(out, NET_KEY, codec.SigningState()) is codec.Rejection.BAD_SIGNATURE


def test_loops_and_setpoints_to_vehicles_the_bridge_flies_are_dropped() -> None:
    r = Router()
    # A frame carrying a vehicle's own system id came back round a loop.
    assert r.from_gcs(*frame_of(heartbeat(), sysid=2), nets()) == []
    assert r.counters.looped == 1
    # Vehicle 2 of network a is flown by the bridge: a second setpoint source would fight.
    flown = nets(commanded={1, 2})
    assert r.from_gcs(*frame_of(setpoint(2)), flown[:1]) == []
    assert r.counters.contested == 1
    # Vehicle 3 was taken over (not commanded): the ground station may fly it.
    assert [s.target for s in r.from_gcs(*frame_of(setpoint(3)), flown)] == [3]
    # Anything but a setpoint goes to a flown vehicle (a mode change: the takeover).
    mode = M.MAVLink_command_long_message(2, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0)
    assert len(r.from_gcs(*frame_of(mode), flown)) == 2


def test_the_gcs_section_names_a_bad_endpoint() -> None:
    assert str(parse_gcs_endpoint("tcpin:127.0.0.1:5760")) == "tcpin:127.0.0.1:5760"
    with pytest.raises(ValueError, match="udpout, udpin, tcp, tcpin"):
        GcsSpec(endpoints=["serial:/dev/ttyUSB0"])
    with pytest.raises(ValueError, match="at least one"):
        GcsSpec(endpoints=[])


def test_tcpin_and_udpin_peers_send_to_every_client_and_hand_over_what_they_send() -> None:
    async def main() -> None:
        got: list[tuple[bytes, object]] = []
        states: list[str] = []
        server = TcpServerPeer(
            Endpoint("tcpin", "127.0.0.1", 0), lambda d, s: got.append((d, s)), states.append
        )
        await server.open()
        r1, w1 = await asyncio.open_connection("127.0.0.1", server.port)
        r2, w2 = await asyncio.open_connection("127.0.0.1", server.port)
        while len(server.clients) < 2:
            await asyncio.sleep(0.01)
        server.send(b"abc")
        assert await r1.readexactly(3) == b"abc" and await r2.readexactly(3) == b"abc"
        w1.write(b"xyz")
        await w1.drain()
        while not got:
            await asyncio.sleep(0.01)
        assert got[0][0] == b"xyz"
        w1.close()
        w2.close()
        await server.close()
        assert sum("connected from" in s for s in states) == 2

        listen = UdpPeer(Endpoint("udpin", "127.0.0.1", 0), lambda d, s: got.append((d, s)), print)
        await listen.open()
        port = listen.transport.get_extra_info("sockname")[1]
        loop = asyncio.get_running_loop()
        inbox: asyncio.Queue = asyncio.Queue()

        class Client(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                inbox.put_nowait(data)

        client, _ = await loop.create_datagram_endpoint(Client, remote_addr=("127.0.0.1", port))
        listen.send(b"nobody yet")  # nobody has spoken: nothing goes out
        assert listen.unsent == len(b"nobody yet")
        client.sendto(b"hello")
        while got[-1][0] != b"hello":
            await asyncio.sleep(0.01)
        listen.send(b"to you")
        assert await asyncio.wait_for(inbox.get(), 2) == b"to you"
        client.close()
        await listen.close()

    asyncio.run(main())


def test_a_missing_gcs_key_or_ntrip_password_is_named_before_anything_opens(tmp_path) -> None:
    from swarmctl.fly.plan import prepare_flight
    from swarmctl.mission.load import parse_mission

    m = parse_mission(
        {
            "formation": {"shape": "rectangle", "rows": 2, "cols": 2, "spacing": 8.0},
            "gcs": {"endpoints": ["udpout:127.0.0.1:14550"], "signing": {"key_file": "g.key"}},
            "rtk": {
                "source": "ntrip://caster.example/MOUNT",
                "username": "me",
                "password_env": "SWARMCTL_TEST_UNSET_PASSWORD",
            },
        }
    )
    problems = dict(prepare_flight(m, tmp_path / "mission.yaml"))
    assert "cannot read" in problems["gcs.signing"] and "g.key" in problems["gcs.signing"]
    assert "SWARMCTL_TEST_UNSET_PASSWORD is not set" in problems["rtk.password_env"]

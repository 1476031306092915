"""COMMAND_ACK matched to the command, its target and our own system/component (issue
20): an ACK addressed to another ground station, or a late duplicate of an earlier
command's retry, never completes our command."""

from __future__ import annotations

import asyncio

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from swarmctl.link.channel import Channel
from swarmctl.link.connection import GCS_COMPID, GCS_SYSID
from swarmctl.link.errors import CommandTimeout
from swarmctl.link.vehicle import Vehicle

ARM = M.MAV_CMD_COMPONENT_ARM_DISARM


class Link:
    """What the vehicle's channel sends on: each command, and a script that answers."""

    def __init__(self) -> None:
        self.sent: list = []
        self.answer = None  # (channel, command message) -> None

    def send(self, msg, address) -> None:
        self.sent.append(msg)
        if self.answer is not None and msg.get_type() == "COMMAND_LONG":
            asyncio.get_running_loop().call_soon(self.answer, msg)


def vehicle() -> tuple[Vehicle, Channel, Link]:
    link = Link()
    ch = Channel(link, 1, ("127.0.0.1", 14540))
    hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 3, 3)
    hb._header = M.MAVLink_header(0, srcSystem=1, srcComponent=1)
    ch.deliver(hb)
    v = Vehicle(ch)
    v.streamer.rate = 10.0  # short waits: 0.05 s a try
    return v, ch, link


def ack(cmd: int, result: int = M.MAV_RESULT_ACCEPTED, system=GCS_SYSID, component=GCS_COMPID):
    m = M.MAVLink_command_ack_message(cmd, result, 0, 0, system, component)
    m._header = M.MAVLink_header(0, srcSystem=1, srcComponent=1)
    return m


def test_an_ack_addressed_to_another_ground_station_does_not_complete_ours() -> None:
    async def main() -> None:
        v, ch, link = vehicle()
        link.answer = lambda _m: ch.deliver(ack(ARM, system=254, component=190))
        with pytest.raises(CommandTimeout):
            await v.command(ARM, 1, retries=3)
        link.answer = lambda _m: ch.deliver(ack(ARM, component=M.MAV_COMP_ID_ONBOARD_COMPUTER))
        with pytest.raises(CommandTimeout):
            await v.command(ARM, 1, retries=3)
        # Ours (and one whose firmware leaves the target out) do.
        link.answer = lambda _m: ch.deliver(ack(ARM))
        await v.command(ARM, 1, retries=3)
        link.answer = lambda _m: ch.deliver(ack(ARM, system=0, component=0))
        await v.command(ARM, 1, retries=3)

    asyncio.run(main())


def test_an_ack_of_another_command_does_not_complete_ours() -> None:
    async def main() -> None:
        v, ch, link = vehicle()
        link.answer = lambda _m: ch.deliver(ack(M.MAV_CMD_NAV_LAND))
        with pytest.raises(CommandTimeout):
            await v.command(ARM, 1, retries=2)

    asyncio.run(main())


def test_a_late_duplicate_ack_does_not_answer_the_next_command_of_that_id() -> None:
    """Arm answered at its third try: the ACKs of its first two come late. The next
    command of that id (a disarm, refused) must get its own answer, not theirs."""

    async def main() -> None:
        v, ch, link = vehicle()
        tries: list = []

        def slow(m) -> None:  # the first two tries' ACKs are held back
            tries.append(m)
            if len(tries) == 3:
                ch.deliver(ack(ARM))

        link.answer = slow
        await v.command(ARM, 1, retries=5)
        answered: list[int] = []

        def refuse(m) -> None:  # the late two arrive first, then the refusal
            ch.deliver(ack(ARM))
            ch.deliver(ack(ARM))
            ch.deliver(ack(ARM, M.MAV_RESULT_DENIED))
            answered.append(1)

        link.answer = refuse
        from swarmctl.link.errors import CommandRejected

        with pytest.raises(CommandRejected):
            await v.command(ARM, 0, retries=2)
        assert answered

    asyncio.run(main())

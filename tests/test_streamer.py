"""The setpoint streamer's rules (pure logic, a minimal stand-in for a vehicle)."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as M

from swarmctl.link.streamer import SetpointStreamer


class FakeConnection:
    """Records the velocity of each frame the streamer sends (decoded by pymavlink)."""

    def __init__(self) -> None:
        self.codec = M.MAVLink(None, 255, 190)
        self.parser = M.MAVLink(None, 0, 0)
        self.velocities: list[tuple] = []

    def send_frames(self, frames, addresses) -> None:
        for buf in frames:
            m = self.parser.decode(bytearray(buf))
            self.velocities.append((m.vx, m.vy, m.vz))


class FakeChannel:
    def __init__(self, connection: FakeConnection) -> None:
        self.connection = connection
        self.conflict = None
        self.address = ("127.0.0.1", 1)


class FakeVehicle:
    sysid = 1
    setpoint_time_ms = 0

    def __init__(self) -> None:
        self.velocity = (0.0, 0.0, 0.0)
        self.velocity_set_at = 0.0
        self.setpoint_sent_at = 0.0
        self.sent: list[tuple[float, tuple]] = []
        self.now = 0.0
        self.ch = FakeChannel(FakeConnection())

    def note_sent(self, now: float) -> None:
        self.setpoint_sent_at = now
        self.sent.append((self.now, self.velocity))


def test_a_velocity_not_renewed_is_replaced_by_zero() -> None:
    s = SetpointStreamer(period=0.05, max_age=0.5)
    v = FakeVehicle()
    s.vehicles[id(v)] = v
    v.velocity, v.velocity_set_at = (3.0, 0.0, 0.0), 0.0
    for k in range(1, 20):
        v.now = 0.05 * k
        s.service(v.now)
    assert v.sent[0][1] == (3.0, 0.0, 0.0)
    assert v.sent[-1][1] == (0.0, 0.0, 0.0)
    assert s.zeroed == 1
    assert all(vel == (3.0, 0.0, 0.0) for t, vel in v.sent if t <= 0.5)
    # What went out on the link is what was recorded as sent.
    assert v.ch.connection.velocities == [vel for _t, vel in v.sent]


def test_re_sends_only_what_the_controller_did_not_send_and_scales_with_speedup() -> None:
    s = SetpointStreamer(period=0.05, max_age=0.5, rate=10.0)  # SITL at speedup 10
    v = FakeVehicle()
    s.vehicles[id(v)] = v
    v.now = v.setpoint_sent_at = 1.0
    s.service(1.001)  # just sent by the controller: nothing re-sent
    assert v.sent == []
    v.now = 1.006  # 0.06 vehicle seconds later at speedup 10
    s.service(v.now)
    assert len(v.sent) == 1

"""One vehicle as the bridge commands it: async verbs that wait until they took effect.

Every command waits for its COMMAND_ACK (re-sent after 0.5 s of vehicle time, as
MAVSDK does, but up to COMMAND_TRIES times: a lossy radio is the normal case) and every
mode change for the HEARTBEAT to show the mode, so a verb that returns has happened on
the vehicle.
"""

from __future__ import annotations

import asyncio
import math
import statistics
from collections import deque

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from swarmctl import timebase
from swarmctl.link import fastpath
from swarmctl.link.channel import Channel
from swarmctl.link.connection import GCS_COMPID, GCS_SYSID
from swarmctl.link.dialects import Dialect, dialect_for
from swarmctl.link.errors import CommandRejected, CommandTimeout, ModeTimeout, TakeoffFailed
from swarmctl.link.gaps import GapLog
from swarmctl.link.streamer import SetpointStreamer
from swarmctl.link.telemetry import Telemetry

M = mavlink
FORCE = 21196
#: Vehicle seconds a command waits for its ACK before it is sent again (MAVSDK's 0.5 s).
#: In vehicle time: under a SITL speedup the vehicle's own timers run as fast as its
#: clock (PX4 disarms 10 s after an arm that no take-off followed), and the retries
#: must keep pace with them, as they would on a real vehicle.
COMMAND_TIMEOUT = 0.5
#: ... but never shorter on the wall than this (the event loop's own jitter).
MIN_COMMAND_WAIT = 0.05
#: Tries before CommandTimeout. A link that loses 20 % of the frames each way loses a
#: try (command or ACK) with p = 1 - 0.8² = 0.36: MAVSDK's 4 tries then fail with
#: p = 1.7 %, which is one flight in three of four vehicles (~20 commands that must
#: pass); 12 fail with p = 5e-6. A vehicle that answers nothing is known from the
#: first command in 6 s of vehicle time.
COMMAND_TRIES = 12
#: A try waits at least this many times the median of the recent ACK round trips, so a
#: slow link (300 ms each way) is not sent every command twice.
RTT_FACTOR = 1.5
#: ... but never more than this many times the plain wait.
MAX_WAIT = 4.0
#: Take-offs tried when the autopilot disarms on the ground before it climbs: PX4
#: (COM_DISARM_PRFLT, 10 s) and ArduCopter (DISARM_DELAY) disarm an arm that no take-off
#: followed soon enough, as when a lossy link ate the take-off command a few times.
TAKEOFF_TRIES = 3
#: Tries of the velocity mode (PX4 OFFBOARD) while the autopilot answers "not yet",
#: COMMAND_TIMEOUT vehicle seconds apart.
VELOCITY_MODE_TRIES = 5
#: Command waits (``ack_wait``) after a command answered at a retry during which the
#: ACKs of its earlier tries are taken for late duplicates, not for answers.
LATE_ACK_WAITS = 2.0
#: Vehicle seconds a mode change waits for the HEARTBEAT to show it before it is asked
#: for again (within the same timeout): an autopilot can accept a change and lose it
#: (PX4's take-off ending in AUTO_LOITER over a change accepted during AUTO_TAKEOFF).
MODE_REREQUEST = 1.5
#: Metres below its target altitude within which PX4 judges a take-off complete
#: (its acceptance radius; the recording: AUTO_LOITER 0.6 and 0.77 m below).
TAKEOFF_ALT_RADIUS = 0.8


class Vehicle:
    """``streamer`` is shared by a swarm; a vehicle alone gets its own (20 Hz wall), which
    keeps the last velocity until changed, as MAVSDK's offboard plugin does."""

    #: Wall seconds between two looks at the telemetry while a verb waits for its effect.
    #: A swarm of a thousand waiting at once would wake the event loop 50 000 times a
    #: second at 20 ms: a flight sets it by the swarm's size (:meth:`poll_for`).
    poll: float = 0.02

    @classmethod
    def poll_for(cls, n: int) -> float:
        """The polling period for ``n`` vehicles waiting at once: 20 ms up to 400, then
        growing so that they wake the loop at most 20 000 times a second (≤ 0.1 s)."""
        return min(0.1, max(0.02, n / 20_000))

    def __init__(self, channel: Channel, streamer: SetpointStreamer | None = None) -> None:
        if channel.heartbeat is None:
            raise ValueError("a vehicle is known only after its first HEARTBEAT")
        self.ch = channel
        #: How every output names it: its system id, or ``"net:sysid"`` (set by a flight
        #: over several MAVLink networks, where a system id is unique only per network).
        self.id: int | str = channel.sysid
        self.dialect: Dialect = dialect_for(channel.heartbeat)
        self.telemetry: Telemetry = channel.telemetry
        self.telemetry.set_mode_names(self.dialect.mode_name)
        #: Re-sends setpoints well inside PX4's COM_OF_LOSS_T and ArduCopter's 3 s
        #: timeout, even at a SITL speedup of 10.
        self.streamer = streamer or SetpointStreamer(max_age=math.inf)
        self._own_streamer = streamer is None
        self.velocity = (0.0, 0.0, 0.0)
        self.velocity_set_at = 0.0
        self.setpoint_sent_at = 0.0
        #: The recent long gaps between two setpoints we sent (stream_gap).
        self._gaps = GapLog(32)
        #: Wall seconds from a command's try to its ACK, of recent ones answered at once.
        self._rtts: deque[float] = deque(maxlen=9)
        #: COMMAND_ACKs this vehicle has sent us (answered commands, at any try).
        self.acks = 0
        #: An arm of ours was ACCEPTED (it may have armed before its HEARTBEAT shows it).
        self.arm_accepted = False
        #: Per command id: ACKs still expected for the earlier tries of the last command
        #: of that id answered after a retry (late duplicates), and until when (wall).
        self._late_acks: dict[int, tuple[int, float]] = {}
        channel.ack_filter = self._stale_ack

    @property
    def sysid(self) -> int:
        return self.ch.sysid

    @property
    def armed(self) -> bool:
        return self.telemetry.armed

    @property
    def mode(self) -> str:
        return self.telemetry.mode

    @property
    def relative_altitude(self) -> float | None:
        return self.telemetry.relative_altitude

    def stream_gap(self, since: float, now: float | None = None) -> float:
        """The longest wall-time gap between two setpoints sent to this vehicle that ended
        after ``since`` (wall), counting the gap still open now while it streams.

        A gap longer than the autopilot's setpoint timeout means the vehicle may have
        left the velocity mode because of us, not because a pilot took it over.
        """
        now = timebase.now() if now is None else now
        streaming = self.streaming and self.setpoint_sent_at
        return self._gaps.longest(since, now - self.setpoint_sent_at if streaming else 0.0)

    # --- commands -----------------------------------------------------------------------
    async def command(
        self,
        cmd: int,
        *params: float,
        retries: int = COMMAND_TRIES,
        timeout: float = COMMAND_TIMEOUT,
        what: str = "command",
    ) -> mavlink.MAVLink_message:
        """Send ``cmd`` until its COMMAND_ACK arrives; raise unless it is ACCEPTED.

        ``timeout`` is vehicle seconds per try (see :data:`COMMAND_TIMEOUT`). The ACK of
        any earlier try ends the wait too: on a link slower than a try, the second
        try's wait gets the first one's answer.
        """
        p = [*params, *[0.0] * (7 - len(params))]
        loop = asyncio.get_running_loop()
        first = loop.time()
        for attempt in range(retries):
            self.ch.send(M.MAVLink_command_long_message(self.sysid, 1, cmd, attempt, *p))
            try:
                ack = await self.ch.wait_for(
                    "COMMAND_ACK", lambda m: self._answers(m, cmd), self.ack_wait(timeout)
                )
            except TimeoutError:
                continue
            if ack.result == M.MAV_RESULT_IN_PROGRESS:
                continue
            self.acks += 1
            if attempt:
                # The other tries may be answered too, later: those ACKs are not the
                # answer to the next command of this id.
                until = timebase.now() + LATE_ACK_WAITS * self.ack_wait(timeout)
                self._late_acks[cmd] = (attempt, until)
            if attempt == 0:
                # Karn's rule: only an answer to the one try sent is a round trip. One
                # that came after a retry would count the waits (sample > wait, so the
                # next wait longer, the next sample longer still, without end).
                self._rtts.append(loop.time() - first)
            if ack.result != M.MAV_RESULT_ACCEPTED:
                raise CommandRejected(cmd, ack.result, what)
            return ack
        raise CommandTimeout(f"{what}: no COMMAND_ACK from vehicle {self.id} after {retries} tries")

    @staticmethod
    def _answers(m: mavlink.MAVLink_message, cmd: int) -> bool:
        """Whether COMMAND_ACK ``m`` answers our command ``cmd``: the same command, and
        addressed to us (our system and component; 0 where a firmware leaves the
        target out, as MAVLink 1 and older ones do), not to another ground station
        whose command was forwarded to the vehicle."""
        if m.command != cmd:
            return False
        system = getattr(m, "target_system", 0) or 0
        component = getattr(m, "target_component", 0) or 0
        return system in (0, GCS_SYSID) and component in (0, GCS_COMPID)

    def _stale_ack(self, m: mavlink.MAVLink_message) -> bool:
        """A late duplicate: the answer to an earlier try of a command already answered
        (its expected count runs down, and out after LATE_ACK_WAITS waits)."""
        late = self._late_acks.get(m.command)
        if late is None or not self._answers(m, m.command):
            return False
        left, until = late
        if timebase.now() > until:
            del self._late_acks[m.command]
            return False
        if left <= 1:
            del self._late_acks[m.command]
        else:
            self._late_acks[m.command] = (left - 1, until)
        return True

    def ack_wait(self, timeout: float = COMMAND_TIMEOUT) -> float:
        """Wall seconds one try waits: ``timeout`` vehicle seconds at the vehicles' clock
        rate (the streamer's), at least :data:`MIN_COMMAND_WAIT`, and at least
        :data:`RTT_FACTOR` times the median round trip of the recent commands answered
        at their first try (up to :data:`MAX_WAIT` times the plain wait)."""
        wait = max(MIN_COMMAND_WAIT, timeout / self.streamer.rate)
        if self._rtts:
            wait = min(max(wait, RTT_FACTOR * statistics.median(self._rtts)), MAX_WAIT * wait)
        return wait

    async def request_streams(
        self,
        position_rate: float | None = None,
        extra: dict[int, float] | None = None,
        plan: dict[int, float] | None = None,
    ) -> None:
        """Ask for the telemetry the controller needs (ArduPilot sends none unless asked)
        and turn off what the autopilot streams unasked that the bridge does not read.

        ``extra`` (message id → Hz) is what plugged interfaces want on top (a ground
        station's attitude and GPS status): each stream at the higher of the two rates.
        ``plan`` (message id → Hz, from the link budget: ``swarmctl.link.budget``) sets
        the rates of its streams outright, lower or higher, 0 turning one off.
        """
        streams = dict(self.dialect.streams)
        if position_rate is not None:
            streams[M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] = position_rate
        for msg_id, rate in (extra or {}).items():
            streams[msg_id] = max(rate, streams.get(msg_id, 0.0))
        streams.update(plan or {})
        # What is turned off first: on a link shared by hundreds of vehicles their
        # unasked streams are a flood that delays every ACK until it stops.
        for msg_id, rate in sorted(streams.items(), key=lambda item: item[1] > 0):
            interval = 1e6 / rate if rate > 0 else -1.0  # -1: stop sending it
            try:
                await self.command(
                    M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval, what=f"stream {msg_id}"
                )
            except CommandRejected:
                # Turning off a stream the autopilot does not have (or will not change)
                # costs nothing; a stream the bridge needs must be granted.
                if rate > 0:
                    raise
            except CommandTimeout:
                # Nor is a stream left on worth a flight, if the vehicle answers others
                # (a lossy link); one that answers nothing is known here.
                if rate > 0 or not self.acks:
                    raise

    async def set_mode(self, name: str, timeout: float = 5.0) -> None:
        """DO_SET_MODE until the HEARTBEAT shows ``name``; ``timeout`` is wall seconds.

        An ACCEPTED change can still be lost (PX4 accepts one during AUTO_TAKEOFF and
        then finishes its take-off in AUTO_LOITER): while the HEARTBEAT shows another
        mode it is asked for again every :data:`MODE_REREQUEST` vehicle seconds, within
        the same timeout."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            params = self.dialect.set_mode_params(name, self.armed)
            await self.command(M.MAV_CMD_DO_SET_MODE, *params, what=f"mode {name}")
            again = min(deadline, loop.time() + self.ack_wait(MODE_REREQUEST))
            while self.mode != name and loop.time() < again:
                self.ch.check()
                await asyncio.sleep(self.poll)
            if self.mode == name:
                return
            if loop.time() >= deadline:
                raise ModeTimeout(f"vehicle {self.id} never showed {name}")

    @property
    def ready(self) -> bool:
        """Armable for a take-off, as its dialect judges the telemetry (GPS, home, fix,
        pre-arm; ArduCopter also its EKF). See :meth:`Dialect.not_ready`."""
        return self.dialect.not_ready(self.telemetry) is None

    @property
    def not_ready(self) -> str | None:
        """Why it is not armable yet (None: it is)."""
        return self.dialect.not_ready(self.telemetry)

    async def disarm(self, timeout: float = 5.0) -> None:
        await self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, what="disarm")
        await self.wait_disarmed(timeout)

    async def wait_ready(self, timeout: float = 60.0) -> None:
        """Wait for the pre-flight state a take-off needs (streams must be on: request_streams),
        in the mode it is armed in (ArduCopter: GUIDED, set here)."""
        if self.dialect.arm_mode is not None and self.mode != self.dialect.arm_mode:
            await self.set_mode(self.dialect.arm_mode)
        await self._until(
            lambda: self.ready, timeout, TimeoutError(f"vehicle {self.id} never became ready")
        )

    async def arm(self, force: bool = False, timeout: float = 5.0) -> None:
        await self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, FORCE if force else 0, what="arm")
        self.arm_accepted = True
        await self._until(
            lambda: self.armed, timeout, ModeTimeout(f"vehicle {self.id} never showed armed")
        )

    async def takeoff(
        self, altitude: float, timeout: float = 30.0, within: float | None = None
    ) -> None:
        """Arm if needed and climb to ``altitude`` metres above home; returns once there
        (within ``within`` m of it; default 10 % of it).

        A vehicle that disarms on the ground meanwhile is armed and sent the take-off
        again, up to :data:`TAKEOFF_TRIES` times; ``timeout`` (wall s) is per try. Once
        there it also waits until the autopilot's own take-off is over
        (:meth:`takeoff_finished`): PX4 loses a mode change asked for before.
        """
        if self.dialect.takeoff_in_velocity_mode and self.mode != self.dialect.velocity_mode:
            await self.set_mode(self.dialect.velocity_mode)
        home = self.telemetry.home
        home_amsl = None if home is None else home[2]

        short = 0.1 * altitude if within is None else within

        def there() -> bool:
            return (self.relative_altitude or 0.0) >= altitude - short

        for _ in range(TAKEOFF_TRIES):
            if not self.armed:
                await self.arm()
            await self.command(
                M.MAV_CMD_NAV_TAKEOFF,
                *self.dialect.takeoff_params(altitude, home_amsl),
                what="take-off",
            )
            await self._until(
                lambda: there() or not self.armed,
                timeout,
                TakeoffFailed(f"vehicle {self.id} did not reach {altitude} m"),
            )
            if there():
                await self._until(
                    lambda: self.takeoff_finished(altitude),
                    timeout,
                    TakeoffFailed(f"vehicle {self.id} never finished its take-off"),
                )
                return
        raise TakeoffFailed(
            f"vehicle {self.id} disarmed on the ground {TAKEOFF_TRIES} times before it "
            f"reached {altitude} m"
        )

    def takeoff_finished(self, altitude: float) -> bool:
        """Whether the autopilot's own take-off is over, so that a mode change now is not
        lost to its end: PX4 out of AUTO_TAKEOFF (its HEARTBEAT), or EXTENDED_SYS_STATE
        in the air with the target altitude reached (within TAKEOFF_ALT_RADIUS);
        autopilots that stay in the take-off's mode (ArduCopter) are done when there."""
        mode = self.dialect.takeoff_mode
        if mode is None or self.mode != mode:
            return True
        alt = self.relative_altitude or 0.0
        in_air = self.telemetry.landed_state == M.MAV_LANDED_STATE_IN_AIR
        return in_air and alt >= altitude - TAKEOFF_ALT_RADIUS

    @property
    def streaming(self) -> bool:
        return self in self.streamer

    def send_velocity(self, north: float, east: float, down: float) -> None:
        """Command a velocity in LOCAL_NED (m/s); the stream re-sends it until changed."""
        self.velocity = (float(north), float(east), float(down))
        self.velocity_set_at = timebase.now()
        self.send_setpoint()

    def note_sent(self, now: float) -> None:
        """Record a setpoint sent at ``now`` (wall): the gap since the last one is kept
        when it is long (see :meth:`stream_gap`). Regular gaps of a period or two are
        not kept: only a gap of several periods can matter to an autopilot's timeout,
        and a short history keeps ``stream_gap`` cheap for a thousand vehicles."""
        last = self.setpoint_sent_at
        if last:
            self._gaps.note(now - last, now, self.streamer.period / self.streamer.rate)
        self.setpoint_sent_at = now

    @property
    def setpoint_time_ms(self) -> int:
        """The time_boot_ms a setpoint carries: the vehicle's latest clock reading."""
        return int((self.telemetry.boot_time or 0.0) * 1000)

    def send_setpoint(self) -> None:
        """Send the current velocity once, encoded as every setpoint of the bridge is
        (:func:`fastpath.encode_velocity_setpoints`, the streamer's batches too), with
        this connection's sequence numbers and signing."""
        self.note_sent(timebase.now())
        (frame,) = fastpath.encode_velocity_setpoints(
            self.ch.connection.codec, [self.sysid], [self.setpoint_time_ms], [self.velocity]
        )
        self.ch.send_frame(frame)

    async def start_velocity_control(self) -> None:
        """Stream setpoints and enter the mode that follows them (PX4 OFFBOARD, ArduPilot GUIDED).

        The stream starts first and never pauses: PX4 refuses OFFBOARD unless setpoints
        already stream, and fails safe once they stop for COM_OF_LOSS_T.
        """
        self.send_velocity(0.0, 0.0, 0.0)
        self.streamer.add(self)
        if self.dialect.stream_before_velocity_mode:
            await asyncio.sleep(3 * self.streamer.period / self.streamer.rate)
        for attempt in range(VELOCITY_MODE_TRIES):
            try:
                await self.set_mode(self.dialect.velocity_mode)
                return
            except CommandRejected as exc:
                # "Not yet": the first setpoints were lost on the way (PX4 wants one
                # fresher than its timeout), and the stream goes on meanwhile.
                if exc.result != M.MAV_RESULT_TEMPORARILY_REJECTED:
                    raise
                if attempt == VELOCITY_MODE_TRIES - 1:
                    raise
            await asyncio.sleep(COMMAND_TIMEOUT / self.streamer.rate)

    async def stop_velocity_control(self) -> None:
        self.streamer.remove(self)
        if self._own_streamer:
            await self.streamer.close()

    async def hold(self) -> None:
        """Stop where it is: zero velocity, then the autopilot's own hold mode."""
        if self.streaming:
            self.send_velocity(0.0, 0.0, 0.0)
        await self.set_mode(self.dialect.hold_mode)
        await self.stop_velocity_control()

    def hold_now(self) -> None:
        """Zero velocity and one hold-mode command, without waiting for anything.

        For an exit that cannot wait (a second Ctrl-C): the vehicle stops on the
        zero setpoint and holds on the mode command even if its ACK is never read.
        """
        try:
            if self.streaming:
                self.send_velocity(0.0, 0.0, 0.0)
            params = self.dialect.set_mode_params(self.dialect.hold_mode, self.armed)
            self.ch.send(
                M.MAVLink_command_long_message(
                    self.sysid, 1, M.MAV_CMD_DO_SET_MODE, 0, *params, 0, 0, 0, 0
                )
            )
        except Exception:  # best effort on the way out
            pass
        self.streamer.remove(self)

    def land_now(self) -> None:
        """Zero velocity and one LAND command, without waiting for anything (a second
        Ctrl-C): the vehicle descends where it is even if the ACK is never read."""
        try:
            if self.streaming:
                self.send_velocity(0.0, 0.0, 0.0)
            self.ch.send(
                M.MAVLink_command_long_message(
                    self.sysid, 1, M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, *[math.nan] * 4
                )
            )
        except Exception:  # best effort on the way out
            pass
        self.streamer.remove(self)

    async def land(self) -> None:
        await self.command(
            M.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan, what="land"
        )
        await self._until(
            lambda: self.mode == "LAND", 5.0, ModeTimeout(f"vehicle {self.id} never showed LAND")
        )

    async def return_to_launch(self) -> None:
        await self.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH, what="return to launch")
        await self._until(
            lambda: self.mode == "RTL", 5.0, ModeTimeout(f"vehicle {self.id} never showed RTL")
        )

    async def wait_disarmed(self, timeout: float = 60.0) -> None:
        await self._until(
            lambda: not self.armed, timeout, TimeoutError(f"vehicle {self.id} still armed")
        )

    async def _until(self, done, timeout: float, error: Exception) -> None:
        """Poll the latest telemetry until ``done()``; raise ``error`` after ``timeout`` s."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while not done():
            self.ch.check()
            if loop.time() > deadline:
                raise error
            await asyncio.sleep(self.poll)

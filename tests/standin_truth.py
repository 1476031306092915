"""The SITL stand-in's own view of its vehicles, read as a second client on its TCP port.

Independent of ``swarmctl.link`` on purpose: a plain socket and pymavlink's parser, so a
mistake in the bridge's link layer cannot hide in the check of what the bridge did.
The stand-in (``swarmctl sitl --tcp PORT``) sends every vehicle's traffic to every TCP
client; a reader thread keeps the latest HEARTBEAT, GLOBAL_POSITION_INT and
EXTENDED_SYS_STATE of each system id (and the highest altitude seen), so what a snapshot
returns was sent by the vehicles after the snapshot was asked for, never stale bytes
left in a socket buffer. This client sends nothing, so it commands nothing.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

#: Below this relative altitude (m) a vehicle counts as on the ground.
GROUND_ALT = 0.5


@dataclass(frozen=True)
class VehicleTruth:
    sysid: int
    armed: bool
    mode: str
    relative_alt: float  # m above its home
    landed_state: int | None  # MAV_LANDED_STATE, None if no EXTENDED_SYS_STATE came
    time_boot_ms: int  # the vehicle's (simulated) clock at that position

    @property
    def on_ground(self) -> bool:
        return self.relative_alt < GROUND_ALT

    @property
    def down(self) -> bool:
        """On the ground and disarmed: what a finished landing leaves."""
        return self.on_ground and not self.armed

    def __str__(self) -> str:
        arm = "armed" if self.armed else "disarmed"
        return f"sysid {self.sysid}: {arm}, {self.mode}, {self.relative_alt:.2f} m"


def describe(truth: dict[int, VehicleTruth]) -> str:
    return "; ".join(str(truth[s]) for s in sorted(truth))


class StandinTruth:
    """A passive pymavlink client on the stand-in's TCP server port."""

    def __init__(self, host: str, port: int, connect_timeout: float = 5.0) -> None:
        self.address = (host, port)
        self._sock = socket.create_connection(self.address, timeout=connect_timeout)
        self._sock.settimeout(0.2)
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._lock = threading.Lock()
        # sysid -> (monotonic receive time, message)
        self._heartbeat: dict[int, tuple[float, mavlink.MAVLink_message]] = {}
        self._position: dict[int, tuple[float, mavlink.MAVLink_message]] = {}
        self._landed: dict[int, int] = {}
        self.max_alt: dict[int, float] = {}
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, name="standin-truth", daemon=True)
        self._thread.start()

    def __enter__(self) -> StandinTruth:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._sock.close()

    def _read(self) -> None:
        try:
            while not self._stop.is_set():
                try:
                    data = self._sock.recv(65536)
                except TimeoutError:
                    continue
                if not data:
                    raise ConnectionError(f"the stand-in closed the TCP link {self.address}")
                now = time.monotonic()
                for m in self._parser.parse_buffer(data) or []:
                    self._take(now, m)
        except BaseException as e:  # reported by snapshot(), never lost in a thread
            if not self._stop.is_set():
                self.error = e

    def _take(self, now: float, m: mavlink.MAVLink_message) -> None:
        kind = m.get_type()
        sysid = m.get_srcSystem()
        with self._lock:
            if kind == "HEARTBEAT" and m.get_srcComponent() == 1:
                self._heartbeat[sysid] = (now, m)
            elif kind == "GLOBAL_POSITION_INT":
                self._position[sysid] = (now, m)
                alt = m.relative_alt / 1000.0
                self.max_alt[sysid] = max(self.max_alt.get(sysid, alt), alt)
            elif kind == "EXTENDED_SYS_STATE":
                self._landed[sysid] = m.landed_state

    def snapshot(self, sysids: list[int], timeout: float = 5.0) -> dict[int, VehicleTruth]:
        """Every vehicle's state from a HEARTBEAT and a position sent after this call."""
        since = time.monotonic()
        deadline = since + timeout
        while True:
            if self.error is not None:
                raise AssertionError(f"stand-in truth link failed: {self.error!r}")
            with self._lock:
                fresh = [
                    s
                    for s in sysids
                    if self._heartbeat.get(s, (0.0,))[0] > since
                    and self._position.get(s, (0.0,))[0] > since
                ]
                if len(fresh) == len(sysids):
                    return {s: self._truth(s) for s in sysids}
            if time.monotonic() > deadline:
                missing = sorted(set(sysids) - set(fresh))
                raise AssertionError(
                    f"stand-in truth: no fresh HEARTBEAT and GLOBAL_POSITION_INT from "
                    f"sysids {missing} on tcp:{self.address[0]}:{self.address[1]} "
                    f"within {timeout:g} s"
                )
            time.sleep(0.02)

    def _truth(self, sysid: int) -> VehicleTruth:
        hb = self._heartbeat[sysid][1]
        pos = self._position[sysid][1]
        if hb.autopilot == mavlink.MAV_AUTOPILOT_PX4:
            mode = mavutil.interpret_px4_mode(hb.base_mode, hb.custom_mode)
        else:
            mode = mavutil.mode_string_v10(hb)
        return VehicleTruth(
            sysid=sysid,
            armed=bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
            mode=mode,
            relative_alt=pos.relative_alt / 1000.0,
            landed_state=self._landed.get(sysid),
            time_boot_ms=pos.time_boot_ms,
        )

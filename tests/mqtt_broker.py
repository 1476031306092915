"""A real mosquitto broker for the tests, on 127.0.0.1 and a free port.

Started from Debian's ``mosquitto`` package (``.ci/run`` installs it) with its own
configuration: anonymous, or with a password file and an ACL; optionally with a second,
MQTT-over-WebSockets listener (``websockets=True``) for the browser dashboard.

mosquitto 2.0.11 facts this relies on: a configuration whose only listener is
``protocol websockets`` does not start ("Unable to start any listening sockets"), so the
normal listener always stays; and a websockets listener binds every interface unless it
is ``listener PORT 127.0.0.1`` with ``socket_domain ipv4`` under it (loopback only here).
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
from pathlib import Path

from udp_ports import free_tcp_port

#: Who may do what under the prefix ``swarmctl/#`` when auth is on.
USERS = {"bridge": "bridge-secret", "operator": "operator-secret", "viewer": "viewer-secret"}
ACL = """\
user bridge
topic readwrite swarmctl/#

user operator
topic read swarmctl/#
topic write swarmctl/+/cmd

user viewer
topic read swarmctl/#
"""


def mosquitto_available() -> bool:
    return shutil.which("mosquitto") is not None or Path("/usr/sbin/mosquitto").exists()


class Broker:
    def __init__(
        self,
        folder: Path,
        auth: bool = False,
        port: int | None = None,
        tls: bool = False,
        websockets: bool = False,
    ) -> None:
        self.folder = folder
        self.auth = auth
        self.port = port or free_tcp_port()
        #: The MQTT-over-WebSockets listener's port (None: no such listener).
        self.ws_port: int | None = free_tcp_port() if websockets else None
        self.proc: subprocess.Popen | None = None
        folder.mkdir(parents=True, exist_ok=True)
        lines = [f"listener {self.port} 127.0.0.1", "persistence false", "user root"]
        if tls:
            self.ca_file = make_certificates(folder)
            lines += [
                f"cafile {self.ca_file}",
                f"certfile {folder / 'server.crt'}",
                f"keyfile {folder / 'server.key'}",
            ]
        if auth:
            pw = folder / "passwords"
            pw.touch()
            for user, password in USERS.items():
                subprocess.run(
                    [_exe("mosquitto_passwd"), "-b", str(pw), user, password], check=True
                )
            (folder / "acl").write_text(ACL)
            lines += ["allow_anonymous false", f"password_file {pw}", f"acl_file {folder / 'acl'}"]
        else:
            lines += ["allow_anonymous true"]
        if self.ws_port is not None:
            # After the global options: they apply to every listener (per_listener_settings
            # is false), so the password file and the ACL cover the browser too.
            lines += [
                f"listener {self.ws_port} 127.0.0.1",
                "protocol websockets",
                "socket_domain ipv4",
            ]
        self.config = folder / "mosquitto.conf"
        self.config.write_text("\n".join(lines) + "\n")

    def start(self) -> Broker:
        self.proc = subprocess.Popen(
            [_exe("mosquitto"), "-c", str(self.config)],
            stdout=subprocess.DEVNULL,
            stderr=open(self.folder / "mosquitto.log", "ab"),  # noqa: SIM115
        )
        deadline = time.monotonic() + 10
        ports = [p for p in (self.port, self.ws_port) if p is not None]
        while time.monotonic() < deadline:
            if all(_listening(p) for p in ports):
                return self
            time.sleep(0.02)
        raise RuntimeError(
            f"mosquitto did not start: {(self.folder / 'mosquitto.log').read_text()}"
        )

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(10)
            self.proc = None

    def __enter__(self) -> Broker:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def make_certificates(folder: Path) -> Path:
    """A throw-away CA and a server certificate for 127.0.0.1 (openssl); returns the CA."""

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=folder)

    run(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.crt",
        "-days",
        "2",
        "-subj",
        "/CN=swarmctl test CA",
    )
    run(
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "server.key",
        "-out",
        "server.csr",
        "-subj",
        "/CN=127.0.0.1",
    )
    (folder / "san.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    run(
        "x509",
        "-req",
        "-in",
        "server.csr",
        "-CA",
        "ca.crt",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "server.crt",
        "-days",
        "2",
        "-extfile",
        "san.ext",
    )
    return folder / "ca.crt"


def _exe(name: str) -> str:
    """Debian puts the broker in /usr/sbin, which a non-login PATH may lack."""
    found = shutil.which(name)
    if found:
        return found
    for folder in ("/usr/sbin", "/usr/bin"):
        if Path(folder, name).exists():
            return str(Path(folder, name))
    raise FileNotFoundError(
        f"{name} is not installed (apt-get install mosquitto mosquitto-clients)"
    )

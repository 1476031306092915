"""``swarmctl dashboard``: the server on its own, then the page in real headless Chromium.

The browser tests fly the bundled SITL with MQTT (``swarmctl fly``, in its own process)
through a real mosquitto that has a WebSockets listener, and read what the page shows
(its DOM and ``window.dashboard``).
Chromium is started once for the module. Without Chromium, chromedriver or selenium the
browser tests are skipped, except under CI (``CI`` set), where that is an error.

``SWARMCTL_DASHBOARD_PNG=docs/dashboard.png`` also writes the flight's screenshot there
(how ``docs/dashboard.png`` is made).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from mqtt_broker import USERS, Broker, mosquitto_available
from test_fly import BASE, mission, mission_data

from swarmctl.dashboard.cli import add_parser, cmd_dashboard, ws_url
from swarmctl.dashboard.server import STATIC, DashboardConfig, DashboardServer, plan_from_mission
from swarmctl.mission.load import parse_mission

# The broker (and the browser) run in their own processes: loops here are paced to the
# wall (the live-flight test runs on the wall itself).
pytestmark = pytest.mark.simulated_time(pace=1.0)

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
PREFIX = "swarmctl/dash"
#: North of the start, inside the geofence: the flight is still on it when paused.
ROUTE = {"waypoints": [[50, 0]], "speed": 2.0}
FENCE = {"polygon": [[-20, -25], [70, -25], [70, 25], [-20, 25]]}
SCREENSHOT_ENV = "SWARMCTL_DASHBOARD_PNG"


# --- the server alone (fast) ------------------------------------------------------------
@pytest.fixture
def server() -> Iterator[DashboardServer]:
    config = DashboardConfig("ws://127.0.0.1:9001/", "swarmctl/x", username="viewer")
    with DashboardServer(config, port=0) as s:
        yield s


def get(url: str) -> tuple[int, dict[str, str], bytes]:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def test_the_server_serves_the_page_its_config_and_nothing_else(server, tmp_path):
    status, headers, body = get(server.url)
    assert status == 200 and b"vendor/mqtt.min.js" in body
    assert headers["Content-Type"].startswith("text/html")
    assert "default-src 'self'" in headers["Content-Security-Policy"]
    status, headers, body = get(server.url + "app.js")
    assert status == 200 and headers["Content-Type"].startswith("text/javascript")
    assert get(server.url + "vendor/mqtt.min.js")[0] == 200
    config = json.loads(get(server.url + "config.json")[2])
    assert config["ws_url"] == "ws://127.0.0.1:9001/" and config["prefix"] == "swarmctl/x"
    assert config["username"] == "viewer" and config["password"] is None
    assert config["ask_password"] is True
    # Outside the static folder, missing, a folder, a dotfile: all 404.
    (tmp_path / "secret.txt").write_text("no")
    for path in (
        "../server.py",
        "%2e%2e/server.py",
        "vendor/../../cli.py",
        "nothing.js",
        "vendor",
        "vendor/",
        ".hidden",
        "//etc/passwd",
        "a%00b",
        "x" * 5000,
    ):
        assert get(server.url + path)[0] == 404, path


def test_a_password_is_served_only_when_handed_over():
    config = DashboardConfig("ws://h:1/", "p", username="operator", password="s3cret")
    body = json.loads(config.to_json())
    assert body["password"] == "s3cret" and body["ask_password"] is False


def test_ws_url_and_the_cli_options(tmp_path, capsys):
    assert ws_url("broker.local") == "ws://broker.local:9001/"
    assert ws_url("127.0.0.1:8083") == "ws://127.0.0.1:8083/"
    assert ws_url("[::1]:9001") == "ws://[::1]:9001/"
    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    args = parser.parse_args(["dashboard", "--prefix", "swarmctl/a", "--port", "0"])
    assert args.func is cmd_dashboard and args.host == "127.0.0.1" and args.mqtt.endswith(":9001")
    # A password handed to a page served beyond loopback is refused before serving.
    pw = tmp_path / "pw"
    pw.write_text("x")
    bad = parser.parse_args(
        ["dashboard", "--prefix", "p", "--host", "0.0.0.0", "--username", "u"]
        + ["--password-file", str(pw)]
    )
    assert cmd_dashboard(bad) == 2
    assert "loopback" in capsys.readouterr().err
    assert cmd_dashboard(parser.parse_args(["dashboard"])) == 2  # no prefix, no mission


def test_the_plan_view_comes_from_the_mission():
    m = mission(leader={**BASE["leader"], **ROUTE}, geofence=FENCE)
    plan = plan_from_mission(m)
    assert plan["obstacles"] == [{"type": "circle", "center": [8.0, 9.0], "radius": 2.5}]
    assert plan["geofence"]["polygon"][1] == [70.0, -25.0]
    assert plan["route"] == [[50.0, 0.0]] and plan["route_start"] == [0.0, 0.0]
    assert len(plan["formation"]) == 4


def test_the_vendored_client_is_noted():
    vendor = STATIC / "vendor"
    note = (vendor / "VENDOR.md").read_text()
    assert "5.17.0" in note and "MIT" in note
    assert "MIT License" in (vendor / "LICENSE").read_text()
    import hashlib

    digest = hashlib.sha256((vendor / "mqtt.min.js").read_bytes()).hexdigest()
    assert digest in note


# --- the page in Chromium ---------------------------------------------------------------
def _why_no_browser() -> str | None:
    if not Path(CHROMIUM).exists():
        return "Chromium is not installed (apt-get install chromium chromium-driver)"
    if not Path(CHROMEDRIVER).exists():
        return "chromedriver is not installed (apt-get install chromium-driver)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install selenium)"
    if not mosquitto_available():
        return "mosquitto is not installed (apt-get install mosquitto)"
    return None


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    """One headless Chromium for the module, through Debian's chromedriver (named
    explicitly, so Selenium Manager never tries to download a driver)."""
    reason = _why_no_browser()
    if reason is not None:
        if os.environ.get("CI"):
            raise RuntimeError(f"CI installs Chromium, chromedriver and selenium: {reason}")
        pytest.skip(reason)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in (
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-dev-shm-usage",
        "--window-size=1500,900",
        f"--user-data-dir={tmp_path_factory.mktemp('chromium')}",
    ):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_script_timeout(10)
    _PAGE["driver"] = driver
    try:
        yield driver
    finally:
        _PAGE.clear()
        driver.quit()


#: The driver whose page's events a timed-out wait quotes (set by the browser fixture).
_PAGE: dict[str, Any] = {}


def wait_for(check: Callable[[], Any], timeout: float, what: str, every: float = 0.2) -> Any:
    """Poll ``check`` until it returns something truthy; fail naming ``what`` and quoting
    the page's last events (a flight that went wrong says so there)."""
    end = time.monotonic() + timeout
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}; the page's events: {_events()}")
        time.sleep(every)


def _events() -> list[str]:
    driver = _PAGE.get("driver")
    if driver is None:
        return []
    with contextlib.suppress(Exception):
        return driver.execute_script(
            "return window.dashboard.state.events.slice(-12).map(e => `${e.kind}: ${e.message}`)"
        )
    return []


def page_vehicles(driver) -> list[dict]:
    return driver.execute_script("return window.dashboard.vehicles()")


def ack_state(driver, command: str) -> tuple[str, str] | None:
    """The newest ack line of ``command`` on the page: (data-state, text)."""
    return driver.execute_script(
        "const li = document.querySelector(`#acks li[data-command='${arguments[0]}']`);"
        "return li ? [li.dataset.state, li.textContent] : null;",
        command,
    )


def wait_ack(driver, command: str, timeout: float = 10.0) -> tuple[str, str]:
    """The page's final word on the newest ``command``: (data-state, text), once it is
    past "sent" and "delivered" (accepted, refused, rejected, timeout or failed)."""

    def final() -> tuple[str, str] | None:
        a = ack_state(driver, command)
        return a if a and a[0] not in ("sent", "delivered") else None

    return wait_for(final, timeout, f"the {command} ack")


def click_on_map(driver, north: float, east: float) -> None:
    """A real mouse click on the canvas at the point [north, east] of the plan view."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    canvas = driver.find_element(By.ID, "map")
    x, y, w, h = driver.execute_script(
        "const c = document.getElementById('map');"
        "return [...window.dashboard.toScreen(arguments[0], arguments[1]),"
        " c.clientWidth, c.clientHeight];",
        north,
        east,
    )
    ActionChains(driver).move_to_element_with_offset(canvas, x - w / 2, y - h / 2).click().perform()


def zoom_and_pan(driver) -> None:
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.actions.wheel_input import ScrollOrigin
    from selenium.webdriver.common.by import By

    canvas = driver.find_element(By.ID, "map")
    view = "return {...window.dashboard.view}"
    before = driver.execute_script(view)
    ActionChains(driver).scroll_from_origin(ScrollOrigin.from_element(canvas), 0, -300).perform()
    zoomed = wait_for(
        lambda: (v := driver.execute_script(view))["scale"] > 1.5 * before["scale"] and v,
        5,
        "a zoom",
    )
    assert not zoomed["auto"]  # the operator's view is kept from now on
    # The point under the cursor (the canvas centre) stays put.
    assert zoomed["n"] == pytest.approx(before["n"], abs=0.5)
    assert zoomed["e"] == pytest.approx(before["e"], abs=0.5)
    ActionChains(driver).click_and_hold(canvas).move_by_offset(100, 0).release().perform()
    panned = driver.execute_script(view)
    # Dragged 100 px right: the map's centre is now 100 px further west.
    assert panned["e"] == pytest.approx(zoomed["e"] - 100 / zoomed["scale"], abs=0.5)
    driver.find_element(By.ID, "fit").click()
    assert driver.execute_script(view)["auto"]
    # "fit" is drawn at the next frame. Until then the view is still the zoomed one, and
    # a point picked on the map before it would be picked on that view: wait for the
    # whole to be drawn again (a loaded machine delays the browser's frames).
    wait_for(
        lambda: driver.execute_script(view)["scale"] < zoomed["scale"] / 1.2, 5, "the fitted view"
    )


class FlightProcess:
    """``swarmctl fly`` of the bundled SITL with MQTT, as an operator runs it: its own
    process, so that neither the WebDriver calls nor Chromium share its interpreter (a
    10x speedup leaves the setpoint stream a budget of tens of milliseconds)."""

    def __init__(self, data: dict[str, Any], folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / "mission.yaml"
        path.write_text(yaml.safe_dump(data))
        self.events: list[dict] = []
        self.stderr = folder / "fly.stderr"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "swarmctl", "fly", "--mission", str(path), "--json"]
            + ["--no-plots", "--out", str(folder / "out")],
            stdout=subprocess.PIPE,
            stderr=self.stderr.open("wb"),
            text=True,
        )
        self.reader = threading.Thread(target=self._read, name="fly-events", daemon=True)
        self.reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            with contextlib.suppress(ValueError):
                self.events.append(json.loads(line))

    def end(self) -> dict | None:
        return next((e for e in self.events if e.get("kind") == "end"), None)

    def interrupt(self) -> None:
        """Ctrl-C (hold, then land): a test that failed half-way does not leave it flying."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)

    def finish(self, timeout: float = 30.0) -> int:
        """Wait for the end (killed if it does not come); the exit code."""
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        self.reader.join(5)
        return self.proc.returncode


@pytest.mark.integration
@pytest.mark.realtime  # a real browser keeps the wall's clock
def test_the_page_shows_a_live_flight_and_its_operator_commands(browser, tmp_path):
    started = time.monotonic()
    with Broker(tmp_path / "broker", auth=True, websockets=True) as broker:
        pw = tmp_path / "bridge.pw"
        pw.write_text(USERS["bridge"])
        mqtt = {"host": "127.0.0.1", "port": broker.port, "prefix": PREFIX}
        data = mission_data(
            mqtt={**mqtt, "username": "bridge", "password_file": str(pw)},
            leader={**BASE["leader"], **ROUTE},
            geofence=FENCE,
            flight={"hold_at_end": 60},  # only the operator ends this flight
            # Speedup 5, not 10: Chromium renders on the same two cores, and at 10 a 50 ms
            # stall of the bridge's event loop is half PX4's setpoint timeout, which the
            # supervisor rightly judges a stalled stream (seen under load); at 5, 100 ms.
            sitl={**BASE["sitl"], "speedup": 5.0},
        )
        m = parse_mission(data)
        config = DashboardConfig(
            f"ws://127.0.0.1:{broker.ws_port}/",
            PREFIX,
            username="operator",
            password=USERS["operator"],
            mission=m.name,
            plan=plan_from_mission(m),
        )
        with DashboardServer(config, port=0) as server:
            browser.get(server.url)
            wait_for(
                lambda: browser.execute_script("return window.dashboard.connected()"), 10, "MQTT"
            )
            flight = FlightProcess(data, tmp_path / "fly")
            try:
                _operate(browser, tmp_path)
            except BaseException:
                flight.interrupt()
                raise
            finally:
                code = flight.finish()
    end = flight.end()
    assert end is not None, flight.stderr.read_text()
    assert end["outcome"] == "abort" and end["landed"] and code == 3, end
    wall = time.monotonic() - started
    print(f"dashboard flight test: {wall:.1f} s wall")


def _operate(driver, tmp_path: Path) -> None:
    """What an operator does and sees: four vehicles moving; pause (they stop, and the
    screenshot is taken); resume; a new leader waypoint clicked on the map; abort with
    its confirmation."""
    from selenium.webdriver.common.by import By

    def flying() -> list[dict] | None:
        phase = driver.execute_script("return window.dashboard.state.swarm.phase")
        vs = page_vehicles(driver)
        ok = phase == "trajectory" and len(vs) == 4 and all(v["position"] for v in vs)
        return vs if ok else None

    before = wait_for(flying, 40, "four vehicles in the trajectory phase")
    assert [v["id"] for v in before] == [1, 2, 3, 4]
    rows = driver.find_elements(By.CSS_SELECTOR, "#vehicles tbody tr[data-id]")
    assert [r.get_attribute("data-id") for r in rows] == ["1", "2", "3", "4"]

    def moved() -> bool:
        now = {v["id"]: v["position"] for v in page_vehicles(driver)}
        return all(abs(now[v["id"]][0] - v["position"][0]) > 1.0 for v in before)

    wait_for(moved, 10, "every vehicle to move 1 m north")
    # The table shows the positions too (north cell, 0.1 m).
    north = driver.find_element(By.CSS_SELECTOR, "tr[data-id='1'] td[data-field='north']").text
    assert abs(float(north) - page_vehicles(driver)[0]["position"][0]) < 5.0

    # Pause: acknowledged on the page, and the vehicles slow to zero.
    flying_speed = max(v["speed"] for v in page_vehicles(driver))
    driver.find_element(By.CSS_SELECTOR, "button[data-command='pause']").click()
    state, text = wait_ack(driver, "pause")
    assert state == "accepted" and "accepted by the bridge" in text, text

    def stopped() -> bool:
        vs = page_vehicles(driver)
        return all(v["speed"] is not None and v["speed"] < 0.3 for v in vs)

    wait_for(stopped, 10, "every vehicle's speed below 0.3 m/s")
    assert flying_speed > 1.0  # they were flying the route at 2 m/s when paused
    assert wait_for(lambda: driver.find_element(By.ID, "phase").text == "paused", 5, "paused")
    time.sleep(0.3)  # the table's next refresh
    shot = tmp_path / "dashboard.png"
    assert driver.save_screenshot(str(shot)) and shot.stat().st_size > 10_000
    if os.environ.get(SCREENSHOT_ENV):
        shutil.copyfile(shot, os.environ[SCREENSHOT_ENV])

    # Zoom (the wheel, about the cursor) and pan (a drag); "fit" goes back to the whole.
    zoom_and_pan(driver)

    # Resume (the route goes on), then a new leader waypoint clicked on the map.
    driver.find_element(By.CSS_SELECTOR, "button[data-command='resume']").click()
    state, text = wait_ack(driver, "resume")
    assert state == "accepted", text

    # Move the leader by clicking on the map: the ack comes back and the route follows.
    driver.find_element(By.ID, "move-leader").click()
    click_on_map(driver, 40.0, 5.0)
    state, text = wait_ack(driver, "move_leader")
    assert state == "accepted", text
    route = driver.execute_script("return window.dashboard.state.route")
    assert route[0] == pytest.approx([40.0, 5.0], abs=1.0)

    # Abort asks first; confirmed, it is acknowledged and the flight ends.
    driver.find_element(By.CSS_SELECTOR, "button[data-command='abort']").click()
    assert ack_state(driver, "abort") is None  # nothing sent before the confirmation
    driver.find_element(By.ID, "confirm-abort-yes").click()
    state, text = wait_ack(driver, "abort")
    assert state == "accepted", text


@pytest.mark.integration
def test_a_viewer_logs_in_reads_schema_2_and_is_refused_commands(browser, tmp_path):
    """The page asks for the password (a wrong one is refused), shows a schema 2 swarm
    message, and a viewer's command is shown as rejected by the broker (MQTT 5 PUBACK
    0x87 from the ACL) without any bridge involved."""
    import aiomqtt
    from selenium.webdriver.common.by import By

    from swarmctl.mqtt.payloads import status_payload, swarm_payload_v2
    from swarmctl.mqtt.synthetic import synthetic_status

    status = synthetic_status(4, mission="dash")
    interfaces = {"rtk": {"age": 0.4, "rate": 1.0}}

    async def publish(port: int) -> None:
        async with aiomqtt.Client(
            "127.0.0.1", port, username="bridge", password=USERS["bridge"]
        ) as c:
            online = status_payload("online", "dash", 2, interfaces=interfaces)
            await c.publish(f"{PREFIX}/status", online, qos=1, retain=True)
            body = swarm_payload_v2(status, [1, 2, 3, 4])
            await c.publish(f"{PREFIX}/swarm", body, qos=1, retain=True)

    with Broker(tmp_path / "broker", auth=True, websockets=True) as broker:
        asyncio.run(publish(broker.port))
        config = DashboardConfig(f"ws://127.0.0.1:{broker.ws_port}/", PREFIX, username="viewer")
        with DashboardServer(config, port=0) as server:
            browser.get(server.url)
            form = wait_for(lambda: browser.find_element(By.ID, "login").is_displayed(), 5, "login")
            assert form
            browser.find_element(By.ID, "login-password").send_keys("wrong")
            browser.find_element(By.ID, "login-connect").click()
            error = wait_for(
                lambda: browser.find_element(By.ID, "login-error").text, 10, "a refused login"
            )
            assert "refused" in error
            browser.find_element(By.ID, "login-password").send_keys(USERS["viewer"])
            browser.find_element(By.ID, "login-connect").click()
            vs = wait_for(
                lambda: len(v := page_vehicles(browser)) == 4 and v, 10, "schema 2 vehicles"
            )
            for v, row in zip(vs, status.vehicles, strict=True):
                assert v["id"] == row.id and v["position"] == pytest.approx(list(row.position))
            bridge = lambda: browser.find_element(By.ID, "bridge").text == "online"  # noqa: E731
            wait_for(bridge, 5, "the bridge shown online (retained status)")
            rtk = "#interfaces dd[data-key='rtk.age']"
            wait_for(lambda: browser.find_elements(By.CSS_SELECTOR, rtk), 5, "interfaces")
            assert browser.find_element(By.CSS_SELECTOR, rtk).text == "0.4"
            browser.find_element(By.CSS_SELECTOR, "button[data-command='pause']").click()
            state, text = wait_ack(browser, "pause")
            assert state == "rejected" and "rejected by the broker: not authorized" in text, text

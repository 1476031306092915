"""``swarmctl dashboard``: the flight in a browser, built only from MQTT.

The page (``static/``) connects to the broker over MQTT-over-WebSockets by itself; the
Python side only serves those files and a ``config.json`` telling the page where the
broker is, so the dashboard holds no flight state and needs no new dependency.
"""

from swarmctl.dashboard.server import STATIC, DashboardConfig, DashboardServer, plan_from_mission

__all__ = ["STATIC", "DashboardConfig", "DashboardServer", "plan_from_mission"]

"""The MQTT interface: live telemetry out, operator commands in, through a broker.

``topics`` names the topic tree, ``payloads`` builds (and reads back) the versioned
JSON, ``commands`` validates and dispatches commands, ``interface`` runs the client
beside the flight without ever blocking its control loop, ``monitor`` rebuilds the
operator's view from the broker alone.
"""

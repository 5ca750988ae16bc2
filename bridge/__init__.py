"""The flight bridge: ``spider-hil serve`` and the programs that talk to it.

Grouped by what runs where:

- :mod:`bridge.flight` — the 5 ms process: configuration, the command pipeline, the
  supervisor, the control loop, the service that owns them, the flight recorder;
- :mod:`bridge.backends` — the service's links to a vehicle, one per URI scheme;
- :mod:`bridge.wire` — the API's contract: key expressions and the reply, event and
  telemetry shapes (plain data, no Zenoh), shared by the service and its clients;
- :mod:`bridge.api` — the Zenoh API, both ends of it: the server and its access control,
  the router, the client;
- :mod:`bridge.tools` — the programs built on the client: the outer ``spider-hil`` verbs,
  ``watch``, the Foxglove bridge, ``log``, the demo and the lab check.

Imports point one way: tools → api → flight → backends, and each of them → wire (the API
server validates commands with ``flight.commands`` and hands them to the service; nothing
in ``flight`` or ``backends`` imports Zenoh).
"""

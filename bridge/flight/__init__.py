"""The 5 ms process: what ``spider-hil serve`` runs between the Zenoh edge and a backend.

``config`` (the service's TOML, validated), ``commands`` (one handler per verb: validate on
the caller's thread, apply on the loop's), ``supervisor`` (modes, arming checks,
failsafes), ``loop`` (the fixed-period control loop on a swappable clock), ``service``
(:class:`~bridge.flight.service.FlightService`, which owns the others) and ``recorder``
(flight files). No Zenoh here: the API server in :mod:`bridge.api` calls into it.
"""

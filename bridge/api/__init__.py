"""The Zenoh API, both ends: ``server`` (the service's queryables and publishers),
``security`` (TLS, users and the access-control policy), ``router`` (``spider-hil
router``) and ``client`` (:class:`~bridge.api.client.Vehicle`). Key expressions and
message shapes: :mod:`bridge.wire`."""

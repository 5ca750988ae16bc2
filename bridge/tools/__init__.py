"""Programs built on :mod:`bridge.api.client`: ``cli`` (the outer ``spider-hil`` verbs,
registered through the ``spider_hil.commands`` entry points), ``watch``, ``foxglove`` (the
Foxglove WebSocket bridge), ``log`` (flight files), ``demo`` (``make demo``) and ``lab``
(the real drone's pre-flight check)."""

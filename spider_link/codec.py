"""The MAVLink codec of spider-hil: framing and messages in one namespace.

``from spider_link import codec as mc`` gives both halves, which live apart:

- :mod:`spider_link.framing` — packets: :class:`MavCodec` (encode, decode whole datagrams,
  MAVLink 2 signing with our own checks), :class:`CodecStats`, the size limits;
- :mod:`spider_link.messages` — meaning: the identities and flags of the protocol and a
  constructor/decoder per message (``heartbeat``, ``odometry``/``odometry_to_x``,
  ``hil_actuator_controls``, ``reset_command``, ``command_ack``), units documented.

New code may import either module directly; this one only re-exports them.
"""

from __future__ import annotations

from spider_link.framing import (
    FASTCRC,
    MAX_DATAGRAM_BYTES,
    MAX_PACKET_BYTES,
    MAX_PACKETS_PER_DATAGRAM,
    NEW_STREAM_MAX_AGE,
    SIGNING_EPOCH_UNIX_S,
    CodecStats,
    MavCodec,
    mavlink,
    signing_timestamp_now,
)
from spider_link.messages import (
    ARMED_FLAG,
    LOCKSTEP_FLAG,
    PLANT_COMPONENT_ID,
    RESET_COMMAND,
    SERVICE_COMPONENT_ID,
    SERVICE_SYSTEM_ID,
    TRUTH_COMPONENT_ID,
    command_ack,
    heartbeat,
    hil_actuator_controls,
    odometry,
    odometry_to_x,
    odometry_values,
    odometry_values_to_x,
    reset_command,
)

__all__ = [
    "mavlink",
    "MavCodec",
    "CodecStats",
    "FASTCRC",
    "SIGNING_EPOCH_UNIX_S",
    "NEW_STREAM_MAX_AGE",
    "MAX_PACKET_BYTES",
    "MAX_PACKETS_PER_DATAGRAM",
    "MAX_DATAGRAM_BYTES",
    "RESET_COMMAND",
    "TRUTH_COMPONENT_ID",
    "SERVICE_SYSTEM_ID",
    "SERVICE_COMPONENT_ID",
    "PLANT_COMPONENT_ID",
    "LOCKSTEP_FLAG",
    "ARMED_FLAG",
    "heartbeat",
    "odometry",
    "odometry_to_x",
    "odometry_values",
    "odometry_values_to_x",
    "hil_actuator_controls",
    "reset_command",
    "command_ack",
    "signing_timestamp_now",
]

"""MAVLink 2 framing over pymavlink's generated common dialect: packets, signing, counts.

One :class:`MavCodec` per local MAVLink identity (system id, component id). It packs
messages into packets (signing them when a key is set) and parses whole UDP datagrams,
which may hold several packets. Everything that is dropped is counted in
:attr:`MavCodec.stats` (:class:`CodecStats`). What the messages *mean* — which fields carry
which quantity in which unit — is :mod:`spider_link.messages`; this module knows packets
only (the split pymavlink makes between its ``MAVLink`` parser and the message classes).

Signature verification is done here, not by pymavlink: pymavlink 2.4.50 stores the stream
timestamp *before* it checks the signature (one forged packet with a far-future timestamp
then locks the real sender out) and compares signatures with ``!=``. We verify the HMAC
first with :func:`hmac.compare_digest`, and only an authentic packet moves its stream's
timestamp (stream = ``(system id, component id, link id)``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import struct
import time
from collections.abc import Sequence

from pymavlink.dialects.v20 import common as mavlink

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
    "from_wire_values",
    "signing_timestamp_now",
]

#: True when pymavlink uses the ``fastcrc`` C implementation of the X.25 CRC.
FASTCRC = mavlink.mcrf4xx is not None

#: MAVLink signing timestamps count 10 µs units since 2015-01-01 00:00:00 UTC.
SIGNING_EPOCH_UNIX_S = 1420070400
#: How far behind our own clock a *new* stream's first timestamp may be (10 µs units: 60 s),
#: as in the MAVLink signing spec.
NEW_STREAM_MAX_AGE = 6_000_000


_SIG_LEN = 13  # link id (1) + timestamp (6) + signature (6)
#: A MAVLink 2 packet is at most 280 bytes (10 header + 255 payload + 2 CRC + 13 signature).
MAX_PACKET_BYTES = 280
#: Packets one datagram may carry (our peers send ≤ 6: IMU, sonar, flow, truth, heartbeat,
#: status); more is hostile and ends the datagram.
MAX_PACKETS_PER_DATAGRAM = 8
#: The largest datagram a legal peer sends; larger ones are dropped before decoding.
MAX_DATAGRAM_BYTES = MAX_PACKETS_PER_DATAGRAM * MAX_PACKET_BYTES


_CRC = mavlink.mcrf4xx
_HDR2 = struct.Struct("<cBBBBBBHB")
_CRC16 = struct.Struct("<H")
#: Per message id: (class, decode plan) or None (pymavlink's decoder handles it).
_PLANS: dict[int, tuple | None] = {}


def _plan_for(msg_id: int):
    """Precompute how to turn a message's unpacked payload tuple into constructor args.

    pymavlink's generic decoder recomputes this for every packet (``sum(len_map[:order])``
    per field); we do it once per message type. Types with char arrays keep pymavlink's
    path (their string handling is kept exactly as is).
    """
    cls = mavlink.mavlink_map.get(msg_id)
    if cls is None or any(t.startswith("char") for t in cls.fieldtypes):
        plan = None
    else:
        order_map, len_map = cls.orders, cls.lengths
        if sum(len_map) == len(len_map):
            plan = (cls, tuple(order_map), None)
        else:
            spans = []
            for order in order_map:
                n = len_map[order]
                tip = sum(len_map[:order])
                spans.append((tip, n))
            plan = (cls, None, tuple(spans))
    _PLANS[msg_id] = plan
    return plan


_EXTRA: dict[int, bytes] = {}  # crc_extra byte per message id


def _plan(msg_id: int):
    """The cached decode plan of a message id (see :func:`_plan_for`)."""
    plan = _PLANS.get(msg_id, 0)
    return _plan_for(msg_id) if plan == 0 else plan


def _ctor_args(flat, spans, t: tuple) -> list:
    """Constructor arguments of a message from its unpacked payload tuple (per its plan)."""
    if flat is not None:
        return [t[o] for o in flat]
    return [t[tip] if n == 1 else list(t[tip:tip + n]) for tip, n in spans]


def _crc_of(buf, cls: type, end: int) -> int:
    """MAVLink 2 CRC of ``buf[1:end]`` (header and payload) with the type's ``crc_extra``."""
    extra = _EXTRA.get(cls.id)
    if extra is None:
        extra = _EXTRA[cls.id] = bytes((cls.crc_extra,))
    return _CRC(extra, _CRC(memoryview(buf)[1:end], 0xFFFF))


def _unpack(buf, cls: type, end: int) -> tuple:
    """The payload ``buf[10:end]`` unpacked, zero-extended as MAVLink 2 requires."""
    up = cls.unpacker
    payload = buf[10:end]
    if len(payload) < up.size:
        payload = bytes(payload) + bytes(up.size - len(payload))
    return up.unpack_from(payload)


def from_wire_values(cls: type, values: Sequence):
    """The message object of payload values in wire order (inverse of its ``pack``)."""
    plan = _plan(cls.id)
    if plan is None:
        raise ValueError(f"no wire plan for {cls.__name__}")
    return cls(*_ctor_args(plan[1], plan[2], tuple(values)))


def _fast_decode(pkt: bytearray):
    """Decode one framed MAVLink 2 packet like ``MAVLink.decode`` (no signing), faster.

    Returns None when the type is not on the fast path (the caller falls back to
    pymavlink). Raises ``MAVError`` on a bad CRC, as pymavlink does.
    """
    (_, mlen, incompat, compat, seq, src_sys, src_comp, id_lo, id_hi) = _HDR2.unpack_from(pkt)
    msg_id = id_lo | (id_hi << 16)
    plan = _plan(msg_id)
    if plan is None:
        return None
    cls, flat, spans = plan
    end = 10 + mlen
    crc = _CRC16.unpack_from(pkt, end)[0]
    crc2 = _crc_of(pkt, cls, end)
    if crc != crc2:
        raise mavlink.MAVError(f"invalid MAVLink CRC in msgID {msg_id} 0x{crc:04x} should be "
                               f"0x{crc2:04x}")
    m = cls(*_ctor_args(flat, spans, _unpack(pkt, cls, end)))
    sig_len = _SIG_LEN if incompat & mavlink.MAVLINK_IFLAG_SIGNED else 0
    m._signed = False
    m._msgbuf = pkt
    m._payload = pkt[6:len(pkt) - (2 + sig_len)]
    m._crc = crc
    m._header = mavlink.MAVLink_header(msg_id, incompat, compat, mlen, seq, src_sys, src_comp)
    return m


def signing_timestamp_now() -> int:
    """The current MAVLink signing timestamp (10 µs units since 2015-01-01 UTC)."""
    return int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)


@dataclasses.dataclass
class CodecStats:
    """What a codec received and what it dropped (counts since creation).

    Attributes
    ----------
    rx_packets : int
        Packets accepted and returned by :meth:`MavCodec.decode`.
    rx_bytes : int
        Bytes of all datagrams handed to :meth:`MavCodec.decode`.
    crc_errors : int
        Packets dropped for a bad CRC.
    bad_signature : int
        Signed packets whose HMAC did not verify (signing on).
    unsigned_dropped : int
        Unsigned packets dropped because signing is required.
    replayed : int
        Authentic packets whose timestamp did not advance on their stream (replays,
        duplicates, reordered packets) or a new stream more than 60 s in the past.
    parse_errors : int
        Bytes that were not a MAVLink packet: bad prefix, truncated packet, unknown
        message id, bad flags, undecodable payload.
    tx_packets : int
        Packets encoded.
    """

    rx_packets: int = 0
    rx_bytes: int = 0
    crc_errors: int = 0
    bad_signature: int = 0
    unsigned_dropped: int = 0
    replayed: int = 0
    parse_errors: int = 0
    tx_packets: int = 0

    @property
    def dropped(self) -> int:
        """All packets dropped for any reason."""
        return (self.crc_errors + self.bad_signature + self.unsigned_dropped + self.replayed
                + self.parse_errors)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["dropped"] = self.dropped
        return d


class MavCodec:
    """Encode and decode MAVLink 2 packets as one local identity.

    Parameters
    ----------
    system_id, component_id : int
        Our MAVLink identity (1…255, 0…255), written into every packet we encode.
    signing_key : bytes, optional
        32-byte shared secret. When given, every encoded packet is signed.
    link_id : int
        Signing link id written into our signatures (0…255).
    require_signed : bool, optional
        Drop unsigned incoming packets. Defaults to True when a key is set, False otherwise
        (it cannot be True without a key). Signed packets are always verified when a key
        is set.

    Raises
    ------
    ValueError
        Bad ids or key length.
    """

    def __init__(self, system_id: int, component_id: int, signing_key: bytes | None = None,
                 link_id: int = 0, require_signed: bool | None = None):
        if not 1 <= int(system_id) <= 255:
            raise ValueError(f"system_id must be 1..255, got {system_id}")
        if not 0 <= int(component_id) <= 255:
            raise ValueError(f"component_id must be 0..255, got {component_id}")
        if not 0 <= int(link_id) <= 255:
            raise ValueError(f"link_id must be 0..255, got {link_id}")
        if signing_key is not None:
            signing_key = bytes(signing_key)
            if len(signing_key) != 32:
                raise ValueError(f"signing key must be 32 bytes, got {len(signing_key)}")
        if require_signed is None:
            require_signed = signing_key is not None
        if require_signed and signing_key is None:
            raise ValueError("require_signed=True needs a signing_key")
        self.system_id = int(system_id)
        self.component_id = int(component_id)
        self.link_id = int(link_id)
        self.require_signed = bool(require_signed)
        self._key = signing_key
        self.stats = CodecStats()
        # Encoder: pymavlink signs for us (its signing code is fine on the sending side).
        self._tx = mavlink.MAVLink(None, self.system_id, self.component_id)
        if signing_key is not None:
            self._tx.signing.secret_key = signing_key
            self._tx.signing.link_id = self.link_id
            self._tx.signing.sign_outgoing = True
            self._tx.signing.timestamp = signing_timestamp_now()
        # Decoder: pymavlink frames and CRC-checks; no key, so it never touches signatures.
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True
        #: Newest authentic timestamp per stream ``(sysid, compid, link_id)``.
        self.stream_timestamps: dict[tuple[int, int, int], int] = {}

    @property
    def signing(self) -> bool:
        """True when a key is set (we sign and verify)."""
        return self._key is not None

    # ------------------------------------------------------------------ encode
    def encode(self, msg: mavlink.MAVLink_message) -> bytes:
        """Pack one message as a MAVLink 2 packet (signed when a key is set).

        Parameters
        ----------
        msg : MAVLink_message
            A message of the common dialect (e.g. from :func:`odometry`).

        Returns
        -------
        bytes
            The packet; concatenate several into one datagram if wanted.
        """
        tx = self._tx
        if self._key is not None:
            now = signing_timestamp_now()
            if now > tx.signing.timestamp:
                tx.signing.timestamp = now
        buf = msg.pack(tx)
        tx.seq = (tx.seq + 1) & 0xFF
        self.stats.tx_packets += 1
        return buf

    def encode_payload(self, cls: type, values: Sequence) -> bytes:
        """Pack one message straight from its payload values (the hot-path encoder).

        Byte for byte what :meth:`encode` makes of ``cls(...)`` (MAVLink 2, trailing zeros
        of the payload trimmed, CRC with the dialect's ``crc_extra``) without building the
        message object. With a signing key it falls back to :meth:`encode`.

        Parameters
        ----------
        cls : type
            A generated message class of the dialect, e.g.
            ``mavlink.MAVLink_hil_actuator_controls_message``.
        values : sequence
            The payload fields in wire order (``cls.unpacker``'s format, arrays expanded),
            as the generated ``pack`` passes them.

        Returns
        -------
        bytes
            The packet.
        """
        if self._key is not None:
            return self.encode(from_wire_values(cls, values))
        tx = self._tx
        payload = cls.unpacker.pack(*values)
        n = len(payload)
        while n > 1 and payload[n - 1] == 0:
            n -= 1
        msg_id = cls.id
        head = _HDR2.pack(b"\xfd", n, 0, 0, tx.seq, self.system_id, self.component_id,
                          msg_id & 0xFFFF, msg_id >> 16)
        pkt = head + payload[:n]
        tx.seq = (tx.seq + 1) & 0xFF
        self.stats.tx_packets += 1
        return pkt + _CRC16.pack(_crc_of(pkt, cls, len(pkt)))

    def encode_many(self, msgs: Sequence[mavlink.MAVLink_message]) -> bytes:
        """Pack several messages into one datagram's bytes."""
        return b"".join(self.encode(m) for m in msgs)

    # ------------------------------------------------------------------ decode
    def decode(self, data: bytes) -> list[mavlink.MAVLink_message]:
        """Decode one UDP datagram into the messages it holds that we accept.

        Drops (and counts in :attr:`stats`) CRC failures, garbage, truncated packets, and —
        with a key — unsigned (when required), wrongly signed and replayed packets. Never
        raises on bad input.

        Parameters
        ----------
        data : bytes
            One datagram (one or more concatenated packets).

        Returns
        -------
        list of MAVLink_message
            Accepted messages in arrival order. For verified packets ``get_signed()`` is
            True and ``get_link_id()`` the sender's link id.
        """
        st = self.stats
        n = len(data)
        st.rx_bytes += n
        rx = self._rx
        out: list[mavlink.MAVLink_message] = []
        i = 0
        frames = 0
        # Frame it ourselves, then let pymavlink's generated decoder check the CRC and unpack
        # each packet. A datagram is self-contained: our peers send whole packets back to
        # back, so the first framing or CRC error ends the datagram (the rest is dropped,
        # counted once). No resynchronisation scan: hostile bytes cost O(1) a datagram, not
        # a Python loop over every 0xFD in it.
        while i < n:
            if frames >= MAX_PACKETS_PER_DATAGRAM:
                st.parse_errors += 1
                break
            frames += 1
            b0 = data[i]
            if b0 == 0xFD:
                if n - i < 12:
                    st.parse_errors += 1
                    break
                flags = data[i + 2]
                if flags & ~mavlink.MAVLINK_IFLAG_SIGNED:
                    st.parse_errors += 1
                    break
                total = 12 + data[i + 1] + (_SIG_LEN if flags & 1 else 0)
            elif b0 == 0xFE:
                if n - i < 8:
                    st.parse_errors += 1
                    break
                total = 8 + data[i + 1]
            else:
                st.parse_errors += 1
                break
            if i + total > n:
                st.parse_errors += 1  # truncated packet
                break
            pkt = bytearray(data[i:i + total])
            i += total
            try:
                m = _fast_decode(pkt) if b0 == 0xFD and _CRC is not None else None
                if m is None:
                    m = rx.decode(pkt)
            except mavlink.MAVError as exc:
                if "CRC" in str(exc):
                    st.crc_errors += 1
                else:
                    st.parse_errors += 1
                break
            except Exception:  # noqa: BLE001 - hostile input must never kill the caller
                st.parse_errors += 1
                break
            if isinstance(m, mavlink.MAVLink_unknown):
                st.parse_errors += 1
                continue
            if self._key is not None and not self._check_signing(m):
                continue
            st.rx_packets += 1
            out.append(m)
        return out

    def decode_values(self, data: bytes, msg_id: int) -> tuple | None:
        """The payload values (wire order) of a datagram that is exactly one unsigned
        MAVLink 2 packet of type ``msg_id`` with a good CRC — the hot-path decoder.

        Anything else (another type, several packets, signing in use, a bad CRC) returns
        None and counts nothing: the caller then uses :meth:`decode`, which accounts for it.

        Parameters
        ----------
        data : bytes
            One datagram.
        msg_id : int
            The expected message id (a type without char fields).

        Returns
        -------
        tuple or None
            ``cls.unpacker.unpack`` of the payload (zero-extended like MAVLink 2 requires).
        """
        if self._key is not None:
            return None
        n = len(data)
        if n < 12 or data[0] != 0xFD or data[2] != 0 or n != 12 + data[1]:
            return None
        if (data[7] | (data[8] << 8) | (data[9] << 16)) != msg_id:
            return None
        cls = mavlink.mavlink_map.get(msg_id)
        if cls is None:
            return None
        end = n - 2
        if _crc_of(data, cls, end) != (data[end] | (data[end + 1] << 8)):
            return None
        st = self.stats
        st.rx_bytes += n
        st.rx_packets += 1
        return _unpack(data, cls, end)

    def _check_signing(self, m: mavlink.MAVLink_message) -> bool:
        st = self.stats
        hdr = m.get_header()
        buf = m.get_msgbuf()
        signed = (hdr.incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED) != 0 and len(buf) > _SIG_LEN
        if not signed:
            if self.require_signed:
                st.unsigned_dropped += 1
                return False
            return True
        # 1. authenticity first, constant-time compare
        digest = hashlib.sha256(self._key + bytes(buf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(buf[-6:])):
            st.bad_signature += 1
            return False
        # 2. only an authentic packet may move its stream's timestamp
        link_id = buf[-13]
        tlow, thigh = struct.unpack_from("<IH", buf, len(buf) - 12)
        ts = tlow | (thigh << 32)
        key = (hdr.srcSystem, hdr.srcComponent, link_id)
        last = self.stream_timestamps.get(key)
        if last is not None:
            if ts <= last:
                st.replayed += 1
                return False
        else:
            ours = max(self._tx.signing.timestamp, signing_timestamp_now())
            if ts + NEW_STREAM_MAX_AGE < ours:
                st.replayed += 1
                return False
        self.stream_timestamps[key] = ts
        m._signed = True
        m._link_id = link_id
        return True

"""spider_link: codec (framing, CRC, signing; messages; the split between them), key files, UDP
link and netem (no import cycle with the link)."""

from __future__ import annotations

import math
import struct
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from stack import wait_until

from spider_link import codec as C
from spider_link.codec import MavCodec
from spider_link.keys import KeyFileError, load_key, write_key
from spider_link.netem import Impairer, LinkImpairment, NetemParams, parse_fault_spec
from spider_link.udp import UdpLink, parse_hostport

KEY = bytes(range(1, 33))


def test_fastcrc_is_used():
    assert C.FASTCRC
    assert mavlink.mcrf4xx is not None


def test_odometry_roundtrip_through_pymavlink_peer():
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, 12)
    x[3:6] *= 0.5
    a = MavCodec(1, 1)
    # a plain pymavlink parser is the peer
    peer = mavlink.MAVLink(None)
    m = peer.parse_buffer(a.encode(C.odometry(123_000, x)))[0]
    assert m.get_type() == "ODOMETRY" and m.time_usec == 123_000
    assert m.frame_id == mavlink.MAV_FRAME_LOCAL_NED
    assert m.child_frame_id == mavlink.MAV_FRAME_BODY_FRD
    # float32 on the wire: 1e-6 absolute on values of order 1
    np.testing.assert_allclose(C.odometry_to_x(m), x, atol=1e-6)
    assert math.isnan(m.pose_covariance[0])


def test_actuator_controls_bits():
    a, b = MavCodec(255, 190), MavCodec(1, 1)
    (m,) = b.decode(a.encode(C.hil_actuator_controls(5000, [0.1, 0.2, 0.3, 0.4], True, True)))
    assert m.mode & C.ARMED_FLAG and m.flags & C.LOCKSTEP_FLAG
    np.testing.assert_allclose(m.controls[:4], [0.1, 0.2, 0.3, 0.4], rtol=1e-7)
    (m,) = b.decode(a.encode(C.hil_actuator_controls(0, [0] * 4, False, False)))
    assert not m.mode & C.ARMED_FLAG and not m.flags & C.LOCKSTEP_FLAG


def test_several_packets_per_datagram_and_garbage():
    a, b = MavCodec(1, 1), MavCodec(2, 1)
    dg = a.encode(C.heartbeat()) + a.encode(C.odometry(0, np.zeros(12))) + a.encode(
        C.heartbeat())
    assert [m.get_type() for m in b.decode(dg)] == ["HEARTBEAT", "ODOMETRY", "HEARTBEAT"]
    for junk in (b"", b"\x00", b"\xfd", b"\xfd\xff" * 40, bytes(range(256)), b"hello world"):
        assert b.decode(junk) == []
    assert b.stats.parse_errors > 0
    bad = bytearray(a.encode(C.heartbeat()))
    bad[12] ^= 0x10
    assert b.decode(bytes(bad)) == []
    assert b.stats.crc_errors == 1
    # after garbage the codec still decodes normally
    assert len(b.decode(a.encode(C.heartbeat()))) == 1


def test_signing_drops_and_counts():
    a, b = MavCodec(1, 1, KEY), MavCodec(255, 190, KEY)
    (m,) = b.decode(a.encode(C.heartbeat()))
    assert m.get_signed()
    assert b.decode(MavCodec(1, 1).encode(C.heartbeat())) == []
    assert b.stats.unsigned_dropped == 1
    assert b.decode(MavCodec(1, 1, bytes(32 * [7])).encode(C.heartbeat())) == []
    assert b.stats.bad_signature == 1
    p = a.encode(C.heartbeat())
    assert len(b.decode(p)) == 1 and b.decode(p) == []
    assert b.stats.replayed == 1
    # unsigned accepted when not required, but a signed packet is still verified
    c = MavCodec(255, 190, KEY, require_signed=False)
    assert len(c.decode(MavCodec(1, 1).encode(C.heartbeat()))) == 1
    assert c.decode(MavCodec(1, 1, bytes(32 * [7])).encode(C.heartbeat())) == []


def test_forged_future_timestamp_does_not_lock_out_peer():
    a, b = MavCodec(1, 1, KEY), MavCodec(255, 190, KEY)
    assert len(b.decode(a.encode(C.heartbeat()))) == 1
    forged = bytearray(a.encode(C.heartbeat()))
    forged[-12:-6] = struct.pack("<IH", 0xFFFFFFFF, 0xFFFF)  # far-future timestamp
    forged[-6:] = b"\x00" * 6
    assert b.decode(bytes(forged)) == []
    assert b.stats.bad_signature == 1
    assert len(b.decode(a.encode(C.heartbeat()))) == 1  # the legitimate peer still gets in
    # contrast: pymavlink 2.4.50's own check locks the real sender out
    victim = mavlink.MAVLink(None)
    victim.signing.secret_key = KEY
    victim.parse_buffer(a.encode(C.heartbeat()))
    with pytest.raises(mavlink.MAVError):
        victim.parse_buffer(bytes(forged))
    with pytest.raises(mavlink.MAVError):
        victim.parse_buffer(a.encode(C.heartbeat()))


def test_codec_rejects_bad_arguments():
    with pytest.raises(ValueError):
        MavCodec(0, 1)
    with pytest.raises(ValueError):
        MavCodec(1, 1, b"short")
    with pytest.raises(ValueError):
        MavCodec(1, 1, require_signed=True)


def test_key_files(tmp_path):
    p = tmp_path / "k.hex"
    key = write_key(p)
    assert load_key(p) == key and len(key) == 32
    assert (p.stat().st_mode & 0o077) == 0
    for text, msg in (("abc", "64 hex"), ("zz" * 32, "not a hex"), ("00" * 32, "all-zero")):
        q = tmp_path / f"bad{len(text)}{text[:2]}"
        q.write_text(text)
        with pytest.raises(KeyFileError, match=msg):
            load_key(q)
    with pytest.raises(KeyFileError, match="does not exist"):
        load_key(tmp_path / "missing")


def test_udp_link_roundtrip_and_timeout():
    with UdpLink() as a, UdpLink(remote=None) as b:
        a.remote = b.local_addr
        assert a.send(b"x1") and a.send(b"x2")
        got = []
        deadline = time.monotonic() + 5
        while len(got) < 2 and time.monotonic() < deadline:
            got += b.recv(0.5)
        assert [d for d, _ in got] == [b"x1", b"x2"]
        assert got[0][1] == a.local_addr
        t0 = time.monotonic()
        assert b.recv(0.02) == []
        assert time.monotonic() - t0 >= 0.015
    with pytest.raises(RuntimeError):
        UdpLink().send(b"x")
    assert parse_hostport("127.0.0.1:14560") == ("127.0.0.1", 14560)
    with pytest.raises(ValueError):
        parse_hostport("host:notaport")


def test_a_flooded_socket_reports_its_kernel_drops_and_an_unflooded_one_none():
    """A receiver with a small buffer that nobody reads drops datagrams in the kernel; its
    link says how many (from /proc/net/udp, one read shared by every link of the process
    and at most KERNEL_DROPS_MAX_AGE_S old), and the sender's own socket shows none."""
    with UdpLink(remote=None, rcvbuf_bytes=4096) as rx, UdpLink() as tx:
        tx.remote = rx.local_addr
        assert rx.kernel_drops() == 0 and tx.kernel_drops() == 0
        for _ in range(2000):
            tx.send(b"x" * 512)
        wait_until(lambda: (rx.kernel_drops() or 0) > 0, 5.0, "kernel drops counted")
        assert tx.kernel_drops() == 0
        assert rx.kernel_drops() <= 2000
    assert rx.kernel_drops() is None  # closed: nothing to say


def test_impairer_is_seeded_and_counts():
    p = NetemParams(drop_pct=20, dup_pct=10, corrupt_pct=10)

    def run(seed):
        imp = Impairer(p, seed)
        out = []
        for i in range(1000):
            out += [d for d, _ in imp.submit(i.to_bytes(2, "little") * 4, None, 0)]
        return out, imp.stats

    o1, s1 = run(3)
    o2, _ = run(3)
    o3, _ = run(4)
    assert o1 == o2 and o1 != o3
    # 1000 draws at 20 %: 5-sigma band around 200
    assert 140 < s1.dropped < 260
    assert 50 < s1.duplicated < 150 and 40 < s1.corrupted < 140
    assert len(o1) == 1000 - s1.dropped + s1.duplicated


def test_impairer_delay_and_reorder():
    imp = Impairer(NetemParams(delay_s=0.01, reorder_pct=50, reorder_delay_s=0.02), 1)
    assert imp.submit(b"a", None, 0) == []
    for i in range(1, 10):
        imp.submit(bytes([i]), None, i)
    assert imp.pop_due(9_000_000) == []
    first = [d for d, _ in imp.pop_due(10_000_100)]
    rest = [d for d, _ in imp.pop_due(10**9)]
    assert sorted(first + rest) == sorted([b"a"] + [bytes([i]) for i in range(1, 10)])
    assert imp.stats.reordered > 0 and len(rest) == imp.stats.reordered


def test_impaired_udp_link_delays_in_process():
    imp = LinkImpairment(tx=NetemParams(delay_s=0.03), seed=0)
    with UdpLink(impairment=imp) as a, UdpLink() as b:
        t0 = time.monotonic()
        a.send(b"late", b.local_addr)
        got = []
        deadline = t0 + 5
        while not got and time.monotonic() < deadline:
            a.flush()
            got = b.recv(0.005)
        assert got and got[0][0] == b"late"
        assert time.monotonic() - t0 >= 0.025


def test_fault_spec_parsing():
    d = parse_fault_spec("drop=5,tx.delay_ms=10,rx.dup=2")
    assert d["rx"].drop_pct == 5 and d["tx"].drop_pct == 5
    assert d["tx"].delay_s == pytest.approx(0.01) and d["rx"].delay_s == 0
    assert d["rx"].dup_pct == 2 and d["tx"].dup_pct == 0
    assert not parse_fault_spec("")["rx"].active
    for bad in ("drop", "foo=1", "up.drop=1", "drop=x", "drop=200"):
        with pytest.raises(ValueError):
            parse_fault_spec(bad)


def test_fast_decode_equals_pymavlink_decode():
    """Our per-type decode plan gives exactly pymavlink's messages (all protocol types)."""
    rng = np.random.default_rng(5)
    a = MavCodec(7, 3, KEY)
    ref = mavlink.MAVLink(None)  # no key: pymavlink's decoder, no signature handling
    msgs = []
    for _ in range(50):
        x = rng.normal(size=12)
        msgs += [
            C.odometry(int(rng.integers(0, 2**40)), x, reset_counter=int(rng.integers(256))),
            C.hil_actuator_controls(int(rng.integers(0, 2**40)), rng.uniform(0, 1, 4),
                                    bool(rng.integers(2)), bool(rng.integers(2))),
            C.heartbeat(armed=bool(rng.integers(2))),
            C.reset_command(*rng.normal(size=4)),
            C.command_ack(31010, int(rng.integers(5))),
            mavlink.MAVLink_highres_imu_message(5, *rng.normal(size=13), 2111, 0),
            mavlink.MAVLink_distance_sensor_message(1, 20, 400, int(rng.integers(500)), 1, 0,
                                                   25, 50, 0.0, 0.0, (0, 0, 0, 0), 100),
            mavlink.MAVLink_optical_flow_rad_message(9, 0, 16000, *rng.normal(size=5), 0,
                                                    255, 0, 1.5),
            mavlink.MAVLink_hil_actuator_controls_message(0, [0.0] * 16, 0, 0),  # all zero
            mavlink.MAVLink_statustext_message(6, b"hello"),  # char array: pymavlink path
        ]
    for msg in msgs:
        pkt = a.encode(msg)
        (mine,) = MavCodec(9, 9, KEY).decode(pkt)
        theirs = ref.decode(bytearray(pkt))
        assert mine.get_type() == theirs.get_type()
        assert repr(mine.to_dict()) == repr(theirs.to_dict())  # repr: NaN-aware equality
        h1, h2 = mine.get_header(), theirs.get_header()
        assert (h1.msgId, h1.seq, h1.srcSystem, h1.srcComponent, h1.mlen, h1.incompat_flags) \
            == (h2.msgId, h2.seq, h2.srcSystem, h2.srcComponent, h2.mlen, h2.incompat_flags)
        assert mine.get_crc() == theirs.get_crc() and mine.get_signed()


def _wire_values(msg):
    """A message's payload values in wire order (as its generated ``pack`` passes them)."""
    cls = type(msg)
    vals = []
    for name in cls.ordered_fieldnames:
        v = getattr(msg, name)
        vals.extend(v if isinstance(v, list | tuple) else [v])
    return vals


@pytest.mark.parametrize("make", [
    lambda: C.hil_actuator_controls(987_654_321, [0.1, 0.0, 1.0, 0.5], True, True),
    lambda: C.hil_actuator_controls(5, [0.0, 0.0, 0.0, 0.0], False, False),  # trims zeros
    lambda: C.odometry(123_000, np.linspace(-1, 1, 12), reset_counter=7),
    lambda: C.heartbeat(mavlink.MAV_TYPE_GCS),
])
def test_encode_payload_is_byte_identical_to_pymavlink(make):
    a, b = MavCodec(7, 3), MavCodec(7, 3)
    for _ in range(3):  # sequence numbers advance the same way
        msg = make()
        fast = a.encode_payload(type(msg), _wire_values(msg))
        assert fast == b.encode(msg)
    assert a.stats.tx_packets == b.stats.tx_packets == 3
    # and a plain pymavlink parser takes it
    m = mavlink.MAVLink(None).parse_buffer(fast)[0]
    assert m.get_msgId() == msg.get_msgId() and m.get_seq() == 2


def test_encode_payload_signs_when_keyed():
    tx, rx = MavCodec(7, 3, KEY), MavCodec(255, 190, KEY)
    msg = C.hil_actuator_controls(42, [0.25, 0.5, 0.75, 1.0], True, True)
    got = rx.decode(tx.encode_payload(type(msg), _wire_values(msg)))
    assert len(got) == 1 and got[0].get_signed() and got[0].time_usec == 42
    assert list(got[0].controls[:4]) == [0.25, 0.5, 0.75, 1.0]
    # a second encode carries a newer signature timestamp: not a replay
    assert len(rx.decode(tx.encode_payload(type(msg), _wire_values(msg)))) == 1


def test_odometry_values_encode_like_the_odometry_builder():
    x = np.linspace(-0.9, 0.9, 12)
    a, b = MavCodec(2, 1), MavCodec(2, 1)
    fast = a.encode_payload(mavlink.MAVLink_odometry_message,
                            C.odometry_values(5_000, x, reset_counter=300))
    assert fast == b.encode(C.odometry(5_000, x, reset_counter=300))
    m = MavCodec(255, 190).decode(fast)[0]
    assert m.reset_counter == 300 & 0xFF
    np.testing.assert_allclose(C.odometry_to_x(m), x, atol=1e-6)  # float32 wire


def test_decode_values_fast_path_and_its_refusals():
    odom = mavlink.MAVLINK_MSG_ID_ODOMETRY
    x = np.linspace(-0.9, 0.9, 12)
    tx, rx = MavCodec(2, 1), MavCodec(255, 190)
    pkt = tx.encode(C.odometry(7_000, x, reset_counter=3))
    v = rx.decode_values(pkt, odom)
    assert v is not None and len(v) == 61 and rx.stats.rx_packets == 1
    xv, t, rc = C.odometry_values_to_x(v)
    assert (t, rc) == (7_000, 3)
    np.testing.assert_array_equal(xv, C.odometry_to_x(MavCodec(255, 190).decode(pkt)[0]))
    # everything else is left to decode() (which counts it): None, nothing counted
    bad_crc = bytearray(pkt)
    bad_crc[20] ^= 0xFF
    hb = tx.encode(C.heartbeat())
    for data in (bytes(bad_crc), pkt + hb, hb, pkt[:-3], b"", pkt[:5]):
        assert rx.decode_values(data, odom) is None
    assert rx.decode_values(pkt, mavlink.MAVLINK_MSG_ID_HEARTBEAT) is None
    assert MavCodec(255, 190, KEY).decode_values(MavCodec(2, 1, KEY).encode(
        C.odometry(1, x)), odom) is None  # signing: verified by decode() only
    assert rx.stats.rx_packets == 1 and rx.stats.crc_errors == 0
    # non-finite values are refused like odometry_to_x does
    nan = list(v)
    nan[1] = math.nan
    with pytest.raises(ValueError, match="non-finite"):
        C.odometry_values_to_x(tuple(nan))
    frames = list(v)
    frames[57] = mavlink.MAV_FRAME_LOCAL_NED
    with pytest.raises(ValueError, match="frames"):
        C.odometry_values_to_x(tuple(frames))


def _imported_by(module: str) -> set[str]:
    """The spider_link modules a fresh interpreter has loaded after importing ``module``."""
    import subprocess
    import sys

    code = (f"import sys, {module}; "
            "print(' '.join(m for m in sys.modules if m.startswith('spider_link.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    return set(out.split())


def test_framing_knows_no_messages_and_codec_reexports_both():
    # the split: packets (framing) do not depend on what the messages mean (messages), and
    # spider_link.codec is both under one name, as every caller imports it
    from spider_link import framing, messages

    assert "spider_link.messages" not in _imported_by("spider_link.framing")
    public = (set(framing.__all__) - {"from_wire_values"}) | set(messages.__all__)
    assert set(C.__all__) == public  # from_wire_values: the two halves' own seam
    for name in public:
        home = framing if name in framing.__all__ else messages
        assert getattr(C, name) is getattr(home, name), name


def test_netem_and_udp_import_without_a_cycle():
    # the link takes an impairment; the impairment knows no sockets; only the proxy needs
    # both (spider_link.proxy)
    assert "spider_link.udp" not in _imported_by("spider_link.netem")
    assert "spider_link.proxy" not in _imported_by("spider_link.udp")
    assert {"spider_link.udp", "spider_link.netem"} <= _imported_by("spider_link.proxy")

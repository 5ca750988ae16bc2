"""``spider-hil lab check``: is the drone (its onboard relay) ready to fly?

Checks, in order, each PASS / WARN / FAIL with a one-line detail:

1. **reachability** — a signed HEARTBEAT and TIMESYNC are sent; some authentic packet must
   come back within ``reach_timeout_s`` (a wrong key looks like silence: say so).
2. **clock offset and RTT/loss** — a burst of TIMESYNC requests at ``rate_hz`` for
   ``duration_s`` (default 10 s at 200 Hz): answered fraction (loss), RTT median / p95 /
   max, clock offset (vehicle − host, median). The relay and the software plant both
   answer TIMESYNC; a vehicle that does not gets WARN and inbound loss only.
3. **sensor stream** — during the burst: IMU rate (≈ 200 Hz) and inbound loss from the
   sample-time gaps; flow rate (≈ 60 Hz); ultrasound present.
4. **sensor sanity** (the drone sits still and level on the floor): |accel| ≈ g,
   tilt < 10°, |gyro| small, pressure altitude finite and steady.
5. **battery** — ``SYS_STATUS`` voltage (WARN below 3.7 V, FAIL below 3.5 V; unknown →
   WARN).
6. **session** (signed, the onboard relay only): a relay starts locked and sends a signed
   TIMESYNC challenge (``tc1 = 0``, ``ts1`` = its per-boot nonce) every 100 ms; the check
   answers each like the service does (``tc1`` = our clock, ``ts1`` echoed), so the relay
   must report itself unlocked (``SERVO_OUTPUT_RAW.port`` bit 6 clear) by the end — FAIL
   when it stays locked (docs/relay-session.md). Unlocking arms nothing: the motors stay
   off until the service sends armed commands.

The check never arms anything: it sends HEARTBEAT and TIMESYNC only (and answers a free
relay's challenge), so it never takes a vehicle from the controller that owns it. A vehicle
owned by another controller sends its sensors to its owner only: the check then reports
the owner (item **control**, WARN) and skips the sensor, battery and session items. A
relay it unlocked is free again 2 s after the check ends (docs/protocol.md, "Control
authority").
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time

import numpy as np

from spider_hil.metrics import nearest_rank

__all__ = ["CheckItem", "CheckReport", "run_check"]

G = 9.81
#: SERVO_OUTPUT_RAW.port bit 6 of the onboard relay: no session yet (firmware/src/relay.h).
RELAY_LOCKED = 0x40


@dataclasses.dataclass
class CheckItem:
    name: str
    status: str  # PASS | WARN | FAIL
    detail: str
    values: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class CheckReport:
    target: str
    items: list[CheckItem]

    @property
    def ok(self) -> bool:
        """No FAIL."""
        return all(i.status != "FAIL" for i in self.items)

    def as_dict(self) -> dict:
        return {"target": self.target, "ok": self.ok,
                "items": [dataclasses.asdict(i) for i in self.items]}

    def text(self) -> str:
        lines = [f"lab check {self.target}"]
        lines += [f"  {i.status:4}  {i.name:<16} {i.detail}" for i in self.items]
        lines.append("  => " + ("ready" if self.ok else "NOT ready"))
        return "\n".join(lines)


def _session_item(port: int, locked_seen: bool, challenges: int, signed: bool) -> CheckItem:
    """The relay's session (docs/relay-session.md) from its last ``SERVO_OUTPUT_RAW.port``."""
    values = {"challenges_answered": challenges, "locked": bool(port & RELAY_LOCKED)}
    if port & RELAY_LOCKED:
        why = (f"{challenges} challenge(s) answered: is our clock/key the service's? (see "
               "the relay's challenge_bad)" if challenges else
               "it sent no challenge: its HAL gave no per-boot nonce (0), the relay refuses "
               "to fly")
        return CheckItem("session", "FAIL", f"the relay is still locked: {why}", values)
    if not signed:
        return CheckItem("session", "PASS", "unsigned link: no session (nothing to prove "
                         "without a key)", values)
    if locked_seen or challenges:
        return CheckItem("session", "PASS", f"established: the relay unlocked after "
                         f"{challenges} challenge(s) answered", values)
    return CheckItem("session", "PASS", "already established (the relay was unlocked "
                     "before the check: same service identity, so it carries on)", values)


def run_check(host: str, port: int, key: bytes | None, *, duration_s: float = 10.0,
              rate_hz: float = 200.0, reach_timeout_s: float = 3.0, max_rtt_ms: float = 30.0,
              max_loss_pct: float = 5.0) -> CheckReport:
    """Run the pre-flight link and sensor check against ``host:port``.

    Parameters
    ----------
    host, port : str, int
        The drone's relay (192.168.1.1:14560 over Bluetooth PAN) or a loopback plant/relay.
    key : bytes or None
        32-byte signing key; None for an unsigned link.
    duration_s, rate_hz : float
        The TIMESYNC burst (s, Hz).
    reach_timeout_s : float
        How long to wait for the first authentic answer (s).
    max_rtt_ms, max_loss_pct : float
        FAIL limits on the RTT p95 and the loss.

    Returns
    -------
    CheckReport
    """
    from spider_link import codec as mc
    from spider_link.control import parse_control_report
    from spider_link.udp import UdpLink, is_loopback

    mav = mc.mavlink
    codec = mc.MavCodec(mc.SERVICE_SYSTEM_ID, mc.SERVICE_COMPONENT_ID, key)
    target = f"{host}:{port}"
    items: list[CheckItem] = []
    loopback = is_loopback(host)
    st = {"imu": [], "flow": [], "sonar": [], "rtt": [], "offset": [], "battery": None,
          "types": set(), "hb": None, "relay": None, "relay_locked_seen": False,
          "challenges": 0, "owner": None}

    def on(m, now):
        t = m.get_type()
        st["types"].add(t)
        if t == "HIGHRES_IMU":
            st["imu"].append((int(m.time_usec), (m.xacc, m.yacc, m.zacc),
                              (m.xgyro, m.ygyro, m.zgyro), m.pressure_alt, now))
        elif t == "OPTICAL_FLOW_RAD":
            st["flow"].append(now)
        elif t == "DISTANCE_SENSOR":
            st["sonar"].append(m.current_distance)
        elif t == "TIMESYNC" and m.tc1 != 0 and m.ts1 > 0:
            st["rtt"].append((now - m.ts1) * 1e-6)
            st["offset"].append((m.tc1 - (m.ts1 + now) / 2) * 1e-6)
        elif t == "SYS_STATUS" and m.voltage_battery not in (0, 0xFFFF):
            st["battery"] = m.voltage_battery * 1e-3
        elif t == "HEARTBEAT":
            st["hb"] = m
        elif t == "SERVO_OUTPUT_RAW":
            st["relay"] = m.port
            st["relay_locked_seen"] |= bool(m.port & RELAY_LOCKED)
        elif t == "COMMAND_ACK":
            rep = parse_control_report(m)
            if rep is not None:
                st["owner"] = rep

    with UdpLink(("127.0.0.1" if loopback else "0.0.0.0", 0), remote=(host, port)) as link:
        def pump(timeout_s):
            for data, addr in link.recv(timeout_s):
                if addr[1] != port:
                    continue
                now = time.monotonic_ns()
                for m in codec.decode(data):
                    on(m, now)
                    if key is not None and m.get_type() == "TIMESYNC" and m.tc1 == 0:
                        # the relay's session challenge: answer as the service does
                        link.send(codec.encode(mav.MAVLink_timesync_message(max(1, now),
                                                                            m.ts1)))
                        st["challenges"] += 1

        hb = mc.heartbeat(mav.MAV_TYPE_GCS, autopilot=mav.MAV_AUTOPILOT_INVALID)
        # 1. reachability
        t0 = time.monotonic()
        deadline = t0 + reach_timeout_s
        next_tx = 0.0
        while not st["types"] and time.monotonic() < deadline:
            if time.monotonic() >= next_tx:
                link.send(codec.encode(hb))
                link.send(codec.encode(mav.MAVLink_timesync_message(0, time.monotonic_ns())))
                next_tx = time.monotonic() + 0.2
            pump(0.02)
        if not st["types"]:
            why = (f"{codec.stats.bad_signature} bad signatures: wrong key?"
                   if codec.stats.bad_signature else
                   f"{codec.stats.unsigned_dropped} unsigned packets dropped: the vehicle "
                   "does not sign" if codec.stats.unsigned_dropped else
                   "nothing received (drone on? Bluetooth PAN up? relay loaded? same key?)")
            items.append(CheckItem("reachability", "FAIL",
                                   f"no authentic answer within {reach_timeout_s:g} s: {why}"))
            return CheckReport(target, items)
        items.append(CheckItem("reachability", "PASS",
                               f"answered in {1e3 * (time.monotonic() - t0):.0f} ms "
                               f"({', '.join(sorted(st['types']))})"))
        # 2./3. the burst
        st["rtt"].clear()
        st["offset"].clear()
        st["imu"].clear()
        st["flow"].clear()
        n_req = max(1, int(round(duration_s * rate_hz)))
        period_ns = int(1e9 / rate_hz)
        start = time.monotonic_ns()
        sent = 0
        last_hb = start
        while sent < n_req:
            now = time.monotonic_ns()
            due = start + sent * period_ns
            if now >= due:
                link.send(codec.encode(mav.MAVLink_timesync_message(0, now)))
                sent += 1
                if now - last_hb > 500_000_000:
                    link.send(codec.encode(hb))
                    last_hb = now
            pump(max(0.0, (start + sent * period_ns - time.monotonic_ns()) * 1e-9))
        burst_end = time.monotonic_ns()
        end_wait = time.monotonic() + 0.25  # late TIMESYNC answers
        while time.monotonic() < end_wait:
            pump(0.02)
        elapsed = (burst_end - start) * 1e-9

    rtt = st["rtt"]
    if rtt:
        loss = 100.0 * (1 - min(len(rtt), n_req) / n_req)
        p50, p95, mx = statistics.median(rtt), nearest_rank(rtt, 0.95), max(rtt)
        off = statistics.median(st["offset"])
        bad = p95 > max_rtt_ms or loss > max_loss_pct
        items.append(CheckItem(
            "rtt/loss", "FAIL" if bad else "PASS",
            f"{len(rtt)}/{n_req} TIMESYNC answered (loss {loss:.1f} %), RTT median "
            f"{p50:.2f} ms, p95 {p95:.2f} ms, max {mx:.2f} ms (limits {max_rtt_ms:g} ms, "
            f"{max_loss_pct:g} %)",
            {"loss_pct": loss, "rtt_ms": p50, "rtt_p95_ms": p95, "rtt_max_ms": mx}))
        items.append(CheckItem("clock offset", "PASS",
                               f"vehicle − host {off:.1f} ms (vehicle clock = time since "
                               "relay start)", {"clock_offset_ms": off}))
    else:
        items.append(CheckItem("rtt/loss", "WARN",
                               f"0/{n_req} TIMESYNC answered: the vehicle does not answer "
                               "TIMESYNC (the relay and the software plant both do)",
                               {"loss_pct": None}))
        items.append(CheckItem("clock offset", "WARN", "unknown (no TIMESYNC)"))
    owner = st["owner"]
    if owner is not None and len(st["imu"]) < 10:
        # another controller owns the vehicle: it sends its sensors to its owner only, and
        # the check takes nothing from it (HEARTBEAT and TIMESYNC never claim a vehicle)
        items.append(CheckItem(
            "control", "WARN",
            f"the vehicle is controlled by another controller ({owner.owner.describe()}, "
            f"motors {'armed' if owner.armed else 'not armed'}): sensor, battery and "
            "session checks skipped (its sensor stream goes to its owner only)",
            {"owner": owner.owner.describe(), "owner_armed": owner.armed}))
        return CheckReport(target, items)
    imu = st["imu"]
    if len(imu) < 10:
        items.append(CheckItem("sensor stream", "FAIL",
                               f"{len(imu)} IMU samples in {elapsed:.1f} s (expected ~200 Hz)"))
    else:
        ts = sorted({i[0] for i in imu})
        expected = (ts[-1] - ts[0]) / 5000 + 1
        in_loss = 100.0 * (1 - len(ts) / expected)
        imu_hz = sum(1 for i in imu if i[4] <= burst_end) / elapsed
        flow_hz = sum(1 for t in st["flow"] if t <= burst_end) / elapsed
        bad = in_loss > max_loss_pct or imu_hz < 150
        items.append(CheckItem(
            "sensor stream", "FAIL" if bad else ("PASS" if flow_hz > 40 else "WARN"),
            f"IMU {imu_hz:.0f} Hz (inbound loss {in_loss:.1f} %), flow {flow_hz:.0f} Hz, "
            f"ultrasound {'yes' if st['sonar'] else 'NO'}",
            {"imu_hz": imu_hz, "inbound_loss_pct": in_loss, "flow_hz": flow_hz}))
        acc = np.array([i[1] for i in imu])
        gyro = np.array([i[2] for i in imu])
        alt = np.array([i[3] for i in imu])
        a = acc.mean(axis=0)
        na = float(np.linalg.norm(a))
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, -a[2] / na)))) if na > 0 else 180.0
        g_rms = float(np.sqrt(np.mean(np.sum(gyro**2, axis=1))))
        g_bias = float(np.linalg.norm(gyro.mean(axis=0)))
        problems = []
        if abs(na - G) > 1.0:
            problems.append(f"|accel| {na:.2f} m/s² (≠ g)")
        if tilt > 10.0:
            problems.append(f"tilt {tilt:.1f}° > 10° (not level: the relay will refuse to arm)")
        if g_bias > 0.1:
            problems.append(f"gyro mean {g_bias:.3f} rad/s (moving?)")
        if not np.all(np.isfinite(alt)) or float(np.std(alt)) > 0.5:
            problems.append("pressure altitude not finite or not steady")
        items.append(CheckItem(
            "sensor sanity", "FAIL" if problems else "PASS",
            "; ".join(problems) or f"|accel| {na:.2f} m/s², tilt {tilt:.1f}°, gyro rms "
            f"{g_rms:.3f} rad/s, pressure alt σ {float(np.std(alt)):.3f} m",
            {"accel_norm_mps2": na, "tilt_deg": tilt, "gyro_rms_radps": g_rms}))
    v = st["battery"]
    if v is None:
        items.append(CheckItem("battery", "WARN", "unknown (no SYS_STATUS from the vehicle)"))
    else:
        status = "FAIL" if v < 3.5 else "WARN" if v < 3.7 else "PASS"
        items.append(CheckItem("battery", status, f"{v:.2f} V" + (
            " (charge it)" if status != "PASS" else ""), {"battery_v": v}))
    if st["relay"] is not None:
        items.append(_session_item(st["relay"], st["relay_locked_seen"], st["challenges"],
                                   key is not None))
    if st["relay"] is not None and st["relay"] & 3 == 2:
        items.append(CheckItem("relay", "WARN", "the relay reports a motor cut (latched until "
                               "a disarmed command)"))
    return CheckReport(target, items)

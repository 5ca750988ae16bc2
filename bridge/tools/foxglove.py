"""Flights in Foxglove: the service's Zenoh telemetry as Foxglove channels, live and in MCAP.

One channel set per vehicle ``V`` (the same for the live WebSocket server and for
``spider-hil log export --format mcap``, so one layout serves both):

``/tf`` (``foxglove.FrameTransform``)
    ``world`` → ``V/base_link``, the estimated pose; and ``world`` → ``V/reference``.
``/V/pose``, ``/V/reference_pose`` (``foxglove.PoseInFrame``, frame ``world``)
    Estimated and reference pose (draws as arrows in the 3D panel; plot their fields).
``/V/state`` (JSON, schema ``spider_hil.State``)
    Vehicle time, the 12 states by name in NED/FRD (SI units), the reference, mode, seq.
``/V/rotors`` (JSON, schema ``spider_hil.Rotors``)
    ω² per rotor (rad²/s²) and ω (rad/s).
``/V/mode`` (JSON, schema ``spider_hil.Mode``)
    The supervisor mode, on every change (and with every 50th state).
``/V/events`` (``foxglove.Log``)
    Supervisor events (transitions, refusals, link notices) with their reason.
``/V/loop`` (JSON, schema ``spider_hil.Loop``)
    The loop's timing statistics (1 Hz of wall time, as ``telemetry/loop``).
``/V/bridge`` (JSON, schema ``spider_hil.BridgeStats``)
    This bridge's own counts (received, published, telemetry gaps by ``seq``): nothing is
    dropped silently.

Frames. The vehicle flies in NED with an FRD body; Foxglove's 3D panel is ENU/FLU (z up).
``world`` is the NED origin seen in ENU: ``(x_e, y_e, z_e) = (y_n, x_n, −z_n)``, and the
body ``base_link`` is FLU: ``R_enu_flu = T · R_ned_frd · D`` with ``T`` swapping x/y and
negating z, ``D = diag(1, −1, −1)``. The JSON ``/V/state`` keeps NED/FRD (docs/model.md §1).

Timestamps inside messages are vehicle time (s → ns). Log time: live, the wall clock
(what the WebSocket protocol expects); in MCAP, vehicle time, so plots of both read alike.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Iterable

import numpy as np

from spider_hil.conventions import rotation_ned_frd

__all__ = ["VehicleChannels", "FoxgloveBridge", "ned_to_enu_pose", "STATE_NAMES",
           "SCHEMAS"]

STATE_NAMES = ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad", "vx_mps", "vy_mps",
               "vz_mps", "p_radps", "q_radps", "r_radps")

_T = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_D = np.diag([1.0, -1.0, -1.0])


def _finite_or_none(v) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _num(desc: str) -> dict:
    return {"type": "number", "description": desc}


SCHEMAS: dict[str, dict] = {
    "spider_hil.State": {
        "type": "object", "title": "spider_hil.State",
        "properties": {
            "t_s": _num("vehicle time (s)"), "seq": {"type": "integer"},
            "mode": {"type": "string"},
            **{n: _num(n.replace("_", " in ")) for n in STATE_NAMES},
            "ref": {"type": "object", "properties": {
                "x_m": _num("m"), "y_m": _num("m"), "z_m": _num("m"), "yaw_rad": _num("rad")}},
            "altitude_m": _num("−z (m above the ground)"),
            "battery_v": _num("battery voltage the vehicle reported last (V; null unknown)"),
            "error_m": {"type": "object", "properties": {
                "x": _num("m"), "y": _num("m"), "z": _num("m"), "norm": _num("m")}},
        }},
    "spider_hil.Rotors": {
        "type": "object", "title": "spider_hil.Rotors",
        "properties": {"t_s": _num("vehicle time (s)"),
                       "omega_sq_rad2ps2": {"type": "array", "items": {"type": "number"}},
                       "omega_radps": {"type": "array", "items": {"type": "number"}}}},
    "spider_hil.Mode": {
        "type": "object", "title": "spider_hil.Mode",
        "properties": {"t_s": _num("vehicle time (s)"), "mode": {"type": "string"}}},
    "spider_hil.Loop": {"type": "object", "title": "spider_hil.Loop",
                        "additionalProperties": True},
    "spider_hil.BridgeStats": {
        "type": "object", "title": "spider_hil.BridgeStats",
        "properties": {"received": {"type": "integer"}, "published": {"type": "integer"},
                       "events": {"type": "integer"}, "seq_gaps": {"type": "integer"},
                       "bad_samples": {"type": "integer"}}},
}


def _quat_from_matrix(r: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (Shepperd's method)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, \
            (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, \
            (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, \
            (r[1, 2] + r[2, 1]) / s
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, \
            (r[1, 2] + r[2, 1]) / s, 0.25 * s
    return float(x), float(y), float(z), float(w)


def ned_to_enu_pose(pos_ned_m, roll_rad: float, pitch_rad: float, yaw_rad: float
                    ) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """NED position and FRD attitude → ENU position and FLU orientation ``(x, y, z, w)``.

    Parameters
    ----------
    pos_ned_m : sequence of 3 float
        Position (m, NED).
    roll_rad, pitch_rad, yaw_rad : float
        Z-Y-X Euler angles of ``R_ned_frd`` (rad).

    Returns
    -------
    position_enu_m : tuple of 3 float
    q_xyzw : tuple of 4 float
        Orientation of the FLU body in the ENU world (Foxglove's quaternion order).
    """
    x, y, z = (float(v) for v in pos_ned_m)
    r = _T @ rotation_ned_frd(roll_rad, pitch_rad, yaw_rad) @ _D
    return (y, x, -z), _quat_from_matrix(r)


class VehicleChannels:
    """The Foxglove channels of one vehicle (see the module docstring), in ``context``."""

    def __init__(self, vehicle: str, context, tf_channel) -> None:
        import foxglove
        from foxglove.channels import LogChannel, PoseInFrameChannel

        def js(topic: str, schema: str):
            return foxglove.Channel(topic, schema=foxglove.Schema(
                name=schema, encoding="jsonschema",
                data=json.dumps(SCHEMAS[schema]).encode()), message_encoding="json",
                context=context)

        self.vehicle = vehicle
        self.tf = tf_channel
        self.pose = PoseInFrameChannel(f"/{vehicle}/pose", context=context)
        self.ref_pose = PoseInFrameChannel(f"/{vehicle}/reference_pose", context=context)
        self.state = js(f"/{vehicle}/state", "spider_hil.State")
        self.rotors = js(f"/{vehicle}/rotors", "spider_hil.Rotors")
        self.mode = js(f"/{vehicle}/mode", "spider_hil.Mode")
        self.loop = js(f"/{vehicle}/loop", "spider_hil.Loop")
        self.stats_ch = js(f"/{vehicle}/bridge", "spider_hil.BridgeStats")
        self.events = LogChannel(f"/{vehicle}/events", context=context)
        self.stats = {"received": 0, "published": 0, "events": 0, "seq_gaps": 0,
                      "bad_samples": 0}
        self._last_mode: str | None = None
        self._last_seq: int | None = None
        self._seq_step: int | None = None
        self._n = 0

    def publish_state(self, s: dict, log_time_ns: int) -> bool:
        """One ``telemetry/state`` sample → pose, reference, tf, state, rotors, mode.

        Returns False (and counts ``bad_samples``) for a sample that is not a state.
        """
        from foxglove import messages as fm

        self.stats["received"] += 1
        try:
            t = float(s["t"])
            x = [float(v) for v in s["x"]]
            ref = [float(v) for v in s["ref"]]
            u = [float(v) for v in s["u"]]
            mode = str(s["mode"])
            seq = int(s.get("seq", -1))
            if len(x) != 12 or len(ref) != 4 or len(u) != 4 or not math.isfinite(t):
                raise ValueError("shape")
        except (KeyError, TypeError, ValueError):
            self.stats["bad_samples"] += 1
            return False
        if self._last_seq is not None and seq > self._last_seq:
            step = seq - self._last_seq
            if self._seq_step is None or step < self._seq_step:
                self._seq_step = step
            elif step > self._seq_step:
                self.stats["seq_gaps"] += step // self._seq_step - 1
        self._last_seq = seq
        ts = fm.Timestamp(sec=int(t), nsec=int(round((t - int(t)) * 1e9)) % 1_000_000_000)
        v = self.vehicle
        p_enu, q = ned_to_enu_pose(x[0:3], x[3], x[4], x[5])
        pr_enu, qr = ned_to_enu_pose(ref[0:3], 0.0, 0.0, ref[3])
        pos, rot = fm.Vector3(x=p_enu[0], y=p_enu[1], z=p_enu[2]), \
            fm.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])
        rpos, rrot = fm.Vector3(x=pr_enu[0], y=pr_enu[1], z=pr_enu[2]), \
            fm.Quaternion(x=qr[0], y=qr[1], z=qr[2], w=qr[3])
        pose = fm.Pose(position=pos, orientation=rot)
        rpose = fm.Pose(position=rpos, orientation=rrot)
        self.pose.log(fm.PoseInFrame(timestamp=ts, frame_id="world", pose=pose),
                      log_time=log_time_ns)
        self.ref_pose.log(fm.PoseInFrame(timestamp=ts, frame_id="world", pose=rpose),
                          log_time=log_time_ns)
        for child, tr_, rot_ in ((f"{v}/base_link", pos, rot), (f"{v}/reference", rpos, rrot)):
            self.tf.log(fm.FrameTransform(timestamp=ts, parent_frame_id="world",
                                          child_frame_id=child, translation=tr_,
                                          rotation=rot_), log_time=log_time_ns)
        err = [x[0] - ref[0], x[1] - ref[1], x[2] - ref[2]]
        self.state.log({"t_s": t, "seq": seq, "mode": mode,
                        **dict(zip(STATE_NAMES, x, strict=True)),
                        "ref": {"x_m": ref[0], "y_m": ref[1], "z_m": ref[2],
                                "yaw_rad": ref[3]},
                        "altitude_m": -x[2], "battery_v": _finite_or_none(s.get("battery_v")),
                        "error_m": {"x": err[0], "y": err[1], "z": err[2],
                                    "norm": math.sqrt(sum(e * e for e in err))}},
                       log_time=log_time_ns)
        self.rotors.log({"t_s": t, "omega_sq_rad2ps2": u,
                         "omega_radps": [math.sqrt(max(w, 0.0)) for w in u]},
                        log_time=log_time_ns)
        self._n += 1
        if mode != self._last_mode or self._n % 50 == 0:
            self._last_mode = mode
            self.mode.log({"t_s": t, "mode": mode}, log_time=log_time_ns)
        self.stats["published"] += 1
        return True

    def publish_event(self, ev: dict, log_time_ns: int) -> None:
        """A supervisor event → ``foxglove.Log`` (refusals as WARNING, faults as ERROR)."""
        from foxglove import messages as fm

        t = float(ev.get("t", 0.0) or 0.0)
        level = fm.LogLevel.Info
        if ev.get("rejected") or ev.get("link"):
            level = fm.LogLevel.Warning
        if ev.get("fault") or ev.get("to") in ("FAILSAFE", "KILLED"):
            level = fm.LogLevel.Error
        frm, to = ev.get("from"), ev.get("to")
        head = f"{frm} → {to}: " if frm != to else ""
        self.events.log(fm.Log(
            timestamp=fm.Timestamp(sec=int(t), nsec=int(round((t - int(t)) * 1e9)) %
                                   1_000_000_000),
            level=level, message=head + str(ev.get("reason", "")), name=self.vehicle,
            file="supervisor", line=int(ev.get("seq", 0) or 0)), log_time=log_time_ns)
        self.stats["events"] += 1

    def publish_loop(self, d: dict, log_time_ns: int) -> None:
        self.loop.log(d, log_time=log_time_ns)

    def publish_stats(self, log_time_ns: int) -> None:
        self.stats_ch.log(dict(self.stats), log_time=log_time_ns)


class FoxgloveBridge:
    """Channels for several vehicles in one Foxglove context (a server or an MCAP file)."""

    def __init__(self, vehicles: Iterable[str], context=None) -> None:
        import foxglove
        from foxglove.channels import FrameTransformChannel

        self.context = context if context is not None else foxglove.Context()
        self.tf = FrameTransformChannel("/tf", context=self.context)
        self.vehicles = {v: VehicleChannels(v, self.context, self.tf) for v in vehicles}
        self.lock = threading.Lock()  # zenoh callbacks arrive on several threads

    def __getitem__(self, vehicle: str) -> VehicleChannels:
        return self.vehicles[vehicle]


def run_live(session, vehicles: list[str], host: str, port: int, namespace: str = "spider",
             stop: threading.Event | None = None, on_ready=None) -> dict:
    """Serve ``vehicles``' telemetry over Foxglove's WebSocket protocol until ``stop``.

    Parameters
    ----------
    session : zenoh.Session
        An open session reaching the services (directly or through a router).
    vehicles : list of str
    host, port : str, int
        Where the Foxglove WebSocket server listens (port 0: any free one).
    namespace : str
    stop : threading.Event or None
    on_ready : callable or None
        Called with the server's port once it listens.

    Returns
    -------
    dict
        Per-vehicle bridge counts at the end.
    """
    import time

    import foxglove

    from bridge.wire import Keys

    bridge = FoxgloveBridge(vehicles)
    server = foxglove.start_server(name="spider-hil", host=host, port=port,
                                   context=bridge.context)
    decls = []

    def cb(ch: VehicleChannels, kind: str):
        def on_sample(sample) -> None:
            now = time.time_ns()
            try:
                d = json.loads(sample.payload.to_bytes())
            except ValueError:
                ch.stats["bad_samples"] += 1
                return
            with bridge.lock:
                if kind == "state":
                    ch.publish_state(d, now)
                elif kind == "events":
                    ch.publish_event(d, now)
                else:
                    ch.publish_loop(d, now)
        return on_sample

    for v in vehicles:
        k = Keys(v, namespace)
        ch = bridge[v]
        decls.append(session.declare_subscriber(k.state, cb(ch, "state")))
        decls.append(session.declare_subscriber(k.events, cb(ch, "events")))
        decls.append(session.declare_subscriber(k.loop, cb(ch, "loop")))
    stop = stop or threading.Event()
    if on_ready is not None:
        on_ready(server.port)
    try:
        while not stop.wait(1.0):
            now = time.time_ns()
            with bridge.lock:
                for ch in bridge.vehicles.values():
                    ch.publish_stats(now)
    finally:
        for d in decls:
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closing
                pass
        server.stop()
    return {v: dict(ch.stats) for v, ch in bridge.vehicles.items()}


def export_mcap(flight, path, vehicle: str | None = None, state_every: int = 1) -> dict:
    """Write a recorded flight as MCAP with the live channels; log time = vehicle time.

    Parameters
    ----------
    flight : bridge.flight.recorder.Flight
    path : str or Path
        Output file (overwritten).
    vehicle : str or None
        Topic prefix (default: the flight's vehicle).
    state_every : int
        Every this many rows (1: all, 200 Hz).

    Returns
    -------
    dict
        Messages per topic kind.
    """
    import foxglove

    from bridge.flight.recorder import read_events

    v = vehicle or str(flight.header.get("vehicle", "spider1"))
    ctx = foxglove.Context()
    bridge = FoxgloveBridge([v], ctx)
    ch = bridge[v]
    writer = foxglove.open_mcap(str(path), allow_overwrite=True, context=ctx)
    names = flight.header.get("modes", [])
    rows = flight.rows
    try:
        events = sorted(read_events(flight.path), key=lambda e: float(e.get("t", 0.0)))
        ei = 0
        for i in range(0, rows.size, max(1, int(state_every))):
            r = rows[i]
            t = float(r["t_s"])
            t_ns = int(round(t * 1e9))
            while ei < len(events) and float(events[ei].get("t", 0.0)) <= t:
                ch.publish_event(events[ei], int(round(float(events[ei]["t"]) * 1e9)))
                ei += 1
            ch.publish_state({"t": t, "x": r["x_est"].tolist(), "ref": r["ref"][:4].tolist(),
                              "u": r["u"].tolist(), "mode": names[int(r["mode"])],
                              "seq": i, "battery_v": float(r["battery_v"])}, t_ns)
        for ev in events[ei:]:
            ch.publish_event(ev, int(round(float(ev.get("t", 0.0)) * 1e9)))
    finally:
        writer.close()
    return dict(ch.stats)

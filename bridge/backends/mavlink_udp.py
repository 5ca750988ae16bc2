"""What the MAVLink-over-UDP backends share (``sim+udp``, ``spider+udp``): the service-side
codec and socket, their lifecycle, and the acknowledged reset of the software plant."""

from __future__ import annotations

import time

import numpy as np

from spider_link import codec as mc
from spider_link import control as ctl

from .base import BackendBase, BackendError, VehicleStatus

__all__ = ["MavlinkUdpBackend", "RECV_BATCH", "RestartDetector", "NEW_RUN_SILENCE_S",
           "NEW_RUN_BACK_S", "NEW_RUN_SAMPLES", "CONNECTED_TIMEOUT_S", "VehicleStatus",
           "OWNED_REPORT_STALE_S"]

#: A control report newer than this means another controller owns the vehicle: we send no
#: actuator command (the vehicle answers each of our heartbeats with one while it is owned).
OWNED_REPORT_STALE_S = 1.0
#: While another controller owns the vehicle, our HEARTBEAT goes out this often (s): the
#: vehicle's answer (a report, or its state once it is free) tells us when to take over.
OBSERVE_HEARTBEAT_S = 0.2


#: New-run detection (a vehicle restarted on the same address; docs/protocol.md).
NEW_RUN_SILENCE_S = 0.5
NEW_RUN_BACK_S = 0.5
NEW_RUN_SAMPLES = 5
#: No datagram from the vehicle for this long: ``health().connected`` is False.
CONNECTED_TIMEOUT_S = 0.5

#: Datagrams one drain (one tick) reads at most. The vehicle sends 1–3 a tick; a backlog
#: beyond this waits for the next tick instead of making this one late.
RECV_BATCH = 32


class RestartDetector:
    """Is a sample older than the newest one the start of a new run (a vehicle restart)?

    Only a time ≥ ``NEW_RUN_BACK_S`` older than the newest can be: after a silence of
    ``NEW_RUN_SILENCE_S`` one such sample is enough, otherwise it takes ``NEW_RUN_SAMPLES``
    increasing ones (a reordered or duplicated old datagram is a single sample, not a run).
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._n = 0
        self._t = -1

    def restarted(self, t_usec: int, newest_usec: int, last_rx_ns: int, now_ns: int) -> bool:
        """For a sample stamped ``t_usec`` ≤ the newest one seen (``newest_usec``).

        Time must go back by ``NEW_RUN_BACK_S`` at least, silence or not: a duplicate of the
        newest state (the lockstep plant re-sends it while it hears nothing, e.g. while the
        service stalled) is never a restart.
        """
        if t_usec > newest_usec - NEW_RUN_BACK_S * 1e6:
            self._n = 0
            return False
        if last_rx_ns and now_ns - last_rx_ns > NEW_RUN_SILENCE_S * 1e9:
            return True
        self._n = self._n + 1 if t_usec > self._t else 1
        self._t = t_usec
        return self._n >= NEW_RUN_SAMPLES


class MavlinkUdpBackend(BackendBase):
    """Base of a backend speaking MAVLink 2 over UDP to one vehicle.

    Subclasses set ``uri``, ``host``, ``port``, ``key_path`` and ``acks`` (list of
    ``(command, result)``) and call :meth:`_init_edge_counts` in their constructor, and
    implement ``_drain(datagrams)``, which appends ``COMMAND_ACK``\\ s to ``acks``.
    """

    uri: str
    host: str
    port: int
    key_path: str | None
    acks: list
    _link = None
    _codec = None
    #: our signing link id (set by the service before open: stable per host and vehicle)
    link_id: int = 0
    #: the vehicle's command watchdog (s): a service that stalls longer has had its motors
    #: cut by the vehicle
    watchdog_s: float = 0.1

    def _open_link(self) -> None:
        """Load the signing key, make the codec, bind the socket (raises BackendError)."""
        from spider_link import codec as mc
        from spider_link.keys import load_key
        from spider_link.udp import UdpLink, is_loopback

        key = None
        if self.key_path is not None:
            try:
                key = load_key(self.key_path)
            except (OSError, ValueError) as exc:
                raise BackendError(f"backend {self.uri}: signing key: {exc}") from None
        self._mc = mc
        self._mav = mc.mavlink
        self._codec = mc.MavCodec(mc.SERVICE_SYSTEM_ID, mc.SERVICE_COMPONENT_ID, key,
                                  link_id=self.link_id)
        self._own_sys, self._own_comp = mc.SERVICE_SYSTEM_ID, mc.SERVICE_COMPONENT_ID
        loopback = is_loopback(self.host)
        try:
            # Hostile input is bounded at the socket: only the vehicle's host:port reaches
            # us (connected socket), nothing longer than a legal datagram is decoded, and
            # one drain reads at most RECV_BATCH datagrams (docs/protocol.md, "Hostile input")
            self._link = UdpLink(("127.0.0.1" if loopback else "0.0.0.0", 0),
                                 remote=(self.host, self.port), peer_only=True,
                                 max_datagram_bytes=mc.MAX_DATAGRAM_BYTES,
                                 recv_batch=RECV_BATCH).open()
        except OSError as exc:
            raise BackendError(f"backend {self.uri}: {exc}") from None

    def close(self) -> None:
        """Give the vehicle up (the release command, when we own it: the next controller
        need not wait for our 2 s of silence) and close the socket (idempotent)."""
        if self._link is not None:
            if self.in_control:
                try:
                    # after the loop's last act (motors off): let the vehicle apply it first,
                    # a release is refused while its motors run
                    time.sleep(0.02)
                    for _ in range(2):
                        self._link.send(self._codec.encode(ctl.release_command()))
                except Exception:  # noqa: BLE001 - best effort: silence releases it too
                    pass
            self._link.close()
            self._link = None

    # -- vehicle status and control authority (both backends) ---------------------------
    def _init_vehicle_status(self) -> None:
        self.vehicle = VehicleStatus()
        self._last_observe_hb_ns = 0

    def _vehicle_message(self, m, mid: int, now: int) -> bool:
        """``HEARTBEAT``, ``SYS_STATUS`` and ``COMMAND_ACK`` (control reports, and the
        plant's acknowledgements into ``acks``); True when ``m`` was one of them."""
        mav = self._mav
        v = self.vehicle
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            if m.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                mode, bits, _locked = ctl.parse_custom_mode(m.custom_mode)
                v.mode = mode
                v.cut_reasons = ctl.cut_reasons(bits) if mode == "CUT" else []
            return True
        if mid == mav.MAVLINK_MSG_ID_SYS_STATUS:
            v.battery_v = None if m.voltage_battery in (0, 0xFFFF) else \
                m.voltage_battery * 1e-3
            v.battery_current_a = None if m.current_battery < 0 else \
                m.current_battery * 0.01
            v.battery_remaining_pct = None if m.battery_remaining < 0 else \
                int(m.battery_remaining)
            v.battery_rx_ns = now
            return True
        if mid == mav.MAVLINK_MSG_ID_COMMAND_ACK:
            rep = ctl.parse_control_report(m)
            if rep is None:
                self.acks.append((int(m.command), int(m.result)))
            elif m.target_system in (0, self._own_sys):
                v.owner, v.owner_armed, v.owner_report_ns = rep.owner, rep.armed, now
                v.reports += 1
            return True
        return False

    @property
    def in_control(self) -> bool:
        """False while another controller owns the vehicle (a control report newer than
        ``OWNED_REPORT_STALE_S``): then :meth:`send` sends no actuator command at all."""
        t = self.vehicle.owner_report_ns
        return not t or time.monotonic_ns() - t > OWNED_REPORT_STALE_S * 1e9

    def control_refusal(self) -> str | None:
        """Why arming is refused because another controller owns the vehicle, or None."""
        if self.in_control:
            return None
        v = self.vehicle
        state = "armed: no takeover" if v.owner_armed else \
            f"not armed: free {ctl.OWNER_RELEASE_S:g} s after its owner falls silent"
        return (f"vehicle controlled by another controller ({v.owner.describe()}; {state})"
                if v.owner is not None else "vehicle controlled by another controller")

    def control_status(self) -> dict:
        """``status.link.control``: who controls the vehicle, and our identity."""
        v = self.vehicle
        ours = self.in_control
        return {"state": "ours" if ours else "other",
                "owner": None if ours or v.owner is None else v.owner.describe(),
                "owner_armed": None if ours else v.owner_armed,
                "reports": v.reports,
                "identity": {"system_id": mc.SERVICE_SYSTEM_ID,
                             "component_id": mc.SERVICE_COMPONENT_ID, "link_id": self.link_id,
                             "port": self._link.local_addr[1] if self._link else None}}

    def vehicle_cut(self) -> str | None:
        """The vehicle reports its motors cut (latched): why, or None."""
        v = self.vehicle
        if v.mode != "CUT":
            return None
        return ", ".join(v.cut_reasons) or "reason not reported"

    def battery(self) -> dict:
        """``status.battery``: ``voltage_v``, ``remaining_pct``, ``current_a`` and the
        age of the newest report (``age_s``; None: never reported)."""
        v = self.vehicle
        age = (time.monotonic_ns() - v.battery_rx_ns) * 1e-9 if v.battery_rx_ns else None
        return {"voltage_v": None if v.battery_v is None else round(v.battery_v, 3),
                "remaining_pct": v.battery_remaining_pct,
                "current_a": None if v.battery_current_a is None else
                round(v.battery_current_a, 2),
                "age_s": None if age is None else round(age, 3)}

    def _observe(self, link) -> None:
        """Another controller owns the vehicle: only a HEARTBEAT now and then (no actuator
        command, not even "disarmed, zero")."""
        now = time.monotonic_ns()
        if now - self._last_observe_hb_ns >= OBSERVE_HEARTBEAT_S * 1e9:
            mav = self._mav
            link.send(self._codec.encode(self._mc.heartbeat(
                mav.MAV_TYPE_GCS, autopilot=mav.MAV_AUTOPILOT_INVALID)))
            self._last_observe_hb_ns = now

    def kill_now(self) -> bool:
        """Send the kill command (``spider_link.control.kill_command``) three times: the
        vehicle cuts its motors whoever owns it. False when the link is not open."""
        link = self._link
        if link is None:
            return False
        for _ in range(3):
            link.send(self._codec.encode(ctl.kill_command()))
        return True

    def _init_edge_counts(self) -> None:
        """What the edge dropped, over the link's life (a vehicle restart keeps it)."""
        self.rejected: dict[str, int] = {}
        self.last_reject = ""
        self._reject_noted = False
        self._last_reject_ns = 0
        self._notices: list[str] = []

    def _reject(self, what: str, why: str) -> None:
        """Count a message dropped at the edge (values out of range, non-finite, …); the
        first of a run (none for 1 s before) becomes a notice."""
        self.rejected[what] = self.rejected.get(what, 0) + 1
        self.last_reject = f"{what}: {why}"
        self._last_reject_ns = time.monotonic_ns()
        if not self._reject_noted:
            self._reject_noted = True
            self._notices.append(f"link: dropped {what}: {why} (first of a run; counted in "
                                 "status.link.rejected)")

    def pop_notices(self) -> list[str]:
        """Link notices since the last call (first rejected message of a run, vehicle
        restarts, …), for the service's event stream."""
        if self._reject_noted and time.monotonic_ns() - self._last_reject_ns > 1_000_000_000:
            self._reject_noted = False
        out, self._notices = self._notices, []
        return out

    def link_counters(self) -> dict:
        """What the edge dropped, and send errors (for ``status.link``).

        Returns
        -------
        dict
            ``rx_foreign`` (datagrams from another address), ``rx_oversize`` (longer than
            a legal datagram), ``rx_kernel_drops`` (dropped by the kernel, the socket's
            receive buffer full; None where the OS does not say), ``tx_errors`` /
            ``last_tx_error`` (send failures, e.g. ``ENETDOWN``), the codec's
            ``crc_errors``, ``parse_errors``, ``replayed``, ``unsigned_dropped``,
            ``rejected`` (decoded messages that failed the value checks, by type) and
            ``run_id`` (vehicle restarts seen).
        """
        link, codec = self._link, self._codec
        out: dict = {"run_id": int(self.run_id)}
        if link is not None:
            st = link.stats
            out.update(rx_foreign=st.rx_foreign, rx_oversize=st.rx_oversize,
                       rx_kernel_drops=link.kernel_drops(),
                       tx_errors=st.tx_errors, last_tx_error=st.last_tx_error or None)
        if codec is not None:
            cs = codec.stats
            out.update(crc_errors=cs.crc_errors, parse_errors=cs.parse_errors,
                       replayed=cs.replayed, unsigned_dropped=cs.unsigned_dropped)
        out["rejected"] = dict(self.rejected)
        out["last_rejected"] = self.last_reject or None
        return out

    def _require(self):
        if self._link is None:
            raise BackendError(f"backend {self.uri} is not open")
        return self._link

    def _send_reset(self, x0: np.ndarray | None, timeout_s: float, who: str,
                    hint: str = "") -> None:
        """Send the plant's reset ``COMMAND_LONG`` until acknowledged.

        Raises
        ------
        BackendError
            A refusing acknowledgement, or none within ``timeout_s`` (``who`` names the
            peer in the message, ``hint`` is appended to it).
        """
        link = self._require()
        x = np.zeros(12) if x0 is None else np.asarray(x0, dtype=float)
        data = self._codec.encode(self._mc.reset_command(float(x[0]), float(x[1]),
                                                         float(x[2]), float(x[5])))
        self.acks.clear()
        deadline = time.monotonic() + timeout_s
        cmd = self._mc.RESET_COMMAND
        while time.monotonic() < deadline:
            link.send(data)
            t_end = time.monotonic() + 0.1
            while time.monotonic() < t_end:
                self._drain(link.recv(0.02))
                for c, result in self.acks:
                    if c == cmd:
                        if result != self._mav.MAV_RESULT_ACCEPTED:
                            raise BackendError(f"{who} refused the reset (MAV_RESULT "
                                               f"{result})")
                        return
        raise BackendError(f"{who} at {self.host}:{self.port} did not acknowledge the reset "
                           f"within {timeout_s:g} s{hint}")

    def _drain(self, datagrams) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

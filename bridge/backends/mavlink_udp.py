"""What the MAVLink-over-UDP backends share (``sim+udp``, ``spider+udp``): the service-side
codec and socket, their lifecycle, and the acknowledged reset of the software plant."""

from __future__ import annotations

import time

import numpy as np

from .base import BackendError

__all__ = ["MavlinkUdpBackend", "RECV_BATCH", "RestartDetector", "NEW_RUN_SILENCE_S",
           "NEW_RUN_BACK_S", "NEW_RUN_SAMPLES", "CONNECTED_TIMEOUT_S"]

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


class MavlinkUdpBackend:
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

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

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
        self._codec = mc.MavCodec(mc.SERVICE_SYSTEM_ID, mc.SERVICE_COMPONENT_ID, key)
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
        """Close the socket (idempotent)."""
        if self._link is not None:
            self._link.close()
            self._link = None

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
        link, codec = self._link, getattr(self, "_codec", None)
        out: dict = {"run_id": int(getattr(self, "run_id", 0))}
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

"""Run ``spider-hil plant`` as a subprocess (tests of the plant and of its clients).

>>> with PlantProcess(["--lockstep"]) as plant:       # doctest: +SKIP
...     addr = plant.addresses[0]
...     ...
...     stats = plant.stop()                            # final stats line as a dict
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time

__all__ = ["PlantProcess", "PlantClient", "parse_stats_line", "HostileProxy", "hostile_burst"]

_LISTEN = re.compile(r"plant listening ((?:\S+:\d+ ?)+) \(")


def parse_stats_line(line: str) -> dict[str, float]:
    """``"plant v=1 t=0.5s steps=3 ..."`` → ``{"v": 1, "t": 0.5, "steps": 3, ...}``."""
    out: dict[str, float] = {}
    for k, v in re.findall(r"(\w+)=([-\d.]+)", line):
        out[k] = float(v)
    return out


class PlantProcess:
    """``python -m spider_hil plant --bind 127.0.0.1:0 ARGS`` with its stderr collected.

    Parameters
    ----------
    args : list of str
        Extra plant arguments (``--bind`` is added unless present).
    start_timeout_s : float
        How long to wait for the "listening" line.
    """

    def __init__(self, args: list[str], start_timeout_s: float = 30.0):
        self.args = list(args)
        if "--bind" not in self.args:
            self.args = ["--bind", "127.0.0.1:0", *self.args]
        self.start_timeout_s = start_timeout_s
        self.lines: list[str] = []
        self.addresses: list[tuple[str, int]] = []
        self.proc: subprocess.Popen | None = None
        self._listening = threading.Event()

    def start(self) -> PlantProcess:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen([sys.executable, "-m", "spider_hil", "plant", *self.args],
                                     stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                     text=True, env=env)
        threading.Thread(target=self._reader, daemon=True).start()
        if not self._listening.wait(self.start_timeout_s) or not self.addresses:
            self.kill()
            raise RuntimeError("plant did not start: " + "".join(self.lines[-20:]))
        return self

    def _reader(self) -> None:
        assert self.proc is not None and self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line)
            m = _LISTEN.search(line)
            if m and not self.addresses:
                for hp in m.group(1).split():
                    h, p = hp.rsplit(":", 1)
                    self.addresses.append((h, int(p)))
                self._listening.set()
        self._listening.set()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 20.0) -> dict[str, float]:
        """Signal the plant, wait for it, return its final stats (``returncode`` added)."""
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not any(ln.startswith("final ")
                                                      for ln in self.lines):
            if self.proc.stderr is None or self.proc.stderr.closed:
                break
            time.sleep(0.01)
        final = [ln for ln in self.lines if ln.startswith("final ")]
        d = parse_stats_line(final[-1]) if final else {}
        d["returncode"] = rc
        return d

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def __enter__(self) -> PlantProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.kill()


class PlantClient:
    """One controller of a plant vehicle on its own UDP socket, recording all it receives.

    A test double of a service: it sends what it is told (commands, heartbeats, resets,
    kills) and keeps every message the vehicle sends it, by kind, in arrival order.

    Parameters
    ----------
    plant_addr : (host, port)
        The vehicle's address.
    signing_key : bytes, optional
        32-byte key (sign everything, require signatures).
    link_id : int
        Signing link id of this client's packets.
    system_id, component_id : int
        MAVLink identity (default: the service's, 255/190).
    lockstep : bool
        The lockstep flag of the commands it sends.

    Attributes
    ----------
    t_usec : int
        Time of the newest state received (-1: none yet).
    x : ndarray, shape (12,) or None
        Newest truth state (an ``ODOMETRY`` of any component).
    states, heartbeats, sys_status, reports, acks, timesyncs : list
        Messages received: states (the first message of each state datagram), the
        vehicle's ``HEARTBEAT``, ``SYS_STATUS``, control reports
        (:class:`spider_link.control.Owner`), other ``COMMAND_ACK``, ``TIMESYNC``.
    events : list of (str, message)
        Everything above in arrival order (``"state"``, ``"heartbeat"``, ...).
    """

    def __init__(self, plant_addr, signing_key: bytes | None = None, link_id: int = 0,
                 system_id: int = 255, component_id: int = 190, lockstep: bool = True):
        from spider_link import codec as C
        from spider_link.udp import UdpLink

        self._C = C
        m = C.mavlink
        self._ids = {m.MAVLINK_MSG_ID_ODOMETRY: "odometry",
                     m.MAVLINK_MSG_ID_HIGHRES_IMU: "state",
                     m.MAVLINK_MSG_ID_HEARTBEAT: "heartbeat",
                     m.MAVLINK_MSG_ID_SYS_STATUS: "sys_status",
                     m.MAVLINK_MSG_ID_COMMAND_ACK: "ack",
                     m.MAVLINK_MSG_ID_TIMESYNC: "timesync"}
        self.link = UdpLink(("127.0.0.1", 0), remote=tuple(plant_addr)).open()
        self.codec = C.MavCodec(system_id, component_id, signing_key, link_id=link_id)
        self.lockstep = lockstep
        self.t_usec = -1
        self.x = None
        self.states: list = []
        self.heartbeats: list = []
        self.sys_status: list = []
        self.reports: list = []
        self.acks: list = []
        self.timesyncs: list = []
        self.events: list = []

    @property
    def port(self) -> int:
        """This client's UDP source port."""
        return self.link.local_addr[1]

    def close(self) -> None:
        self.link.close()

    def __enter__(self) -> PlantClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ send
    def send(self, msg) -> None:
        """Encode and send one message."""
        self.link.send(self.codec.encode(msg))

    def command(self, t_usec: int, u_norm4, armed: bool) -> None:
        """Send one ``HIL_ACTUATOR_CONTROLS`` for plant time ``t_usec``."""
        self.send(self._C.hil_actuator_controls(t_usec, u_norm4, armed, self.lockstep))

    def heartbeat(self) -> None:
        """Send a ground station's ``HEARTBEAT``."""
        m = self._C.mavlink
        self.send(self._C.heartbeat(m.MAV_TYPE_GCS, autopilot=m.MAV_AUTOPILOT_INVALID))

    # ------------------------------------------------------------------ receive
    def poll(self, timeout_s: float = 0.02) -> bool:
        """Take what arrives within ``timeout_s``; True if a newer state came."""
        from spider_link import control as K

        C = self._C
        new = False
        for data, _ in self.link.recv(timeout_s):
            msgs = self.codec.decode(data)
            first_state = True
            for msg in msgs:
                kind = self._ids.get(msg.get_msgId())
                if kind in ("odometry", "state"):
                    if kind == "odometry":
                        self.x = C.odometry_to_x(msg)
                    if first_state:
                        first_state = False
                        self.states.append(msg)
                        self.events.append(("state", msg))
                        if msg.time_usec > self.t_usec:
                            self.t_usec, new = int(msg.time_usec), True
                elif kind == "heartbeat":
                    self.heartbeats.append(msg)
                    self.events.append(("heartbeat", msg))
                elif kind == "sys_status":
                    self.sys_status.append(msg)
                    self.events.append(("sys_status", msg))
                elif kind == "ack":
                    rep = K.parse_control_report(msg)
                    if rep is not None:
                        self.reports.append(rep)
                        self.events.append(("report", rep))
                    else:
                        self.acks.append(msg)
                        self.events.append(("ack", msg))
                elif kind == "timesync":
                    self.timesyncs.append(msg)
                    self.events.append(("timesync", msg))
        return new

    def wait(self, pred, timeout_s: float = 10.0) -> bool:
        """Poll until ``pred()`` is true or ``timeout_s`` (wall clock) has passed."""
        deadline = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() >= deadline:
                return False
            self.poll(0.01)
        return True

    def step(self, u_norm4, armed: bool = True, timeout_s: float = 10.0,
             retry_s: float = 0.02) -> int:
        """Lockstep: command the newest state's time, wait for a newer state (re-sending
        the same command every ``retry_s``); return its time."""
        if self.t_usec < 0:
            raise RuntimeError("no state yet")
        t = self.t_usec
        deadline = time.monotonic() + timeout_s
        while True:
            self.command(t, u_norm4, armed)
            if self.poll(retry_s) or self.wait(lambda: self.t_usec > t, retry_s):
                return self.t_usec
            if time.monotonic() >= deadline:
                raise TimeoutError(f"no state after t_usec={t} within {timeout_s} s")

    def handshake(self, timeout_s: float = 10.0) -> int:
        """Send HEARTBEATs until a state arrives; return its time."""
        deadline = time.monotonic() + timeout_s
        n = len(self.states)
        while len(self.states) == n:
            if time.monotonic() >= deadline:
                raise TimeoutError("no state from the plant")
            self.heartbeat()
            self.poll(0.05)
        return self.t_usec

    def send_command(self, msg, timeout_s: float = 10.0):
        """Send a ``COMMAND_LONG`` and return its ``COMMAND_ACK`` (TimeoutError if none)."""
        n = len(self.acks)
        self.send(msg)
        if not self.wait(lambda: len(self.acks) > n, timeout_s):
            raise TimeoutError(f"no COMMAND_ACK for command {msg.command}")
        return self.acks[-1]

    def reset(self, x_m=0.0, y_m=0.0, z_m=0.0, yaw_rad=0.0, timeout_s: float = 10.0) -> int:
        """Send a reset; return the ``COMMAND_ACK`` result (the next run's states follow:
        :attr:`t_usec` is reset to -1 on accept)."""
        n = len(self.acks)
        self.send(self._C.reset_command(x_m, y_m, z_m, yaw_rad))
        if not self.wait(lambda: len(self.acks) > n, timeout_s):
            raise TimeoutError("no COMMAND_ACK for the reset")
        res = int(self.acks[-1].result)
        if res == self._C.mavlink.MAV_RESULT_ACCEPTED:
            self.t_usec = -1
            self.wait(lambda: self.t_usec >= 0, timeout_s)
        return res


class HostileProxy:
    """client ⇄ proxy ⇄ plant on loopback, with the hostile part of a network in between.

    Forwards both ways (a thread) and injects datagrams toward the client from the proxy's
    own address — the vehicle's address as the client sees it: what a buggy relay or an
    attacker on the Bluetooth PAN can send. ``silent`` drops everything both ways.

    Parameters
    ----------
    target : (host, port)
        The plant's address.
    transform : callable or None
        ``transform(datagram) -> list of datagrams`` applied to what the plant sends before
        it goes on to the client (drop packets, add forged ones, …).
    """

    def __init__(self, target, transform=None):
        from spider_link.udp import UdpLink

        self.transform = transform
        self.front = UdpLink(("127.0.0.1", 0)).open()
        self.back = UdpLink(("127.0.0.1", 0), remote=target).open()
        self.client = None
        self.silent = False
        self._inject: list[bytes] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    @property
    def addr(self):
        """The proxy's address (give it to the client as the vehicle's)."""
        return self.front.local_addr

    def inject(self, datagrams: list[bytes]) -> None:
        """Send these to the client from the vehicle's address (next pass of the thread)."""
        with self._lock:
            self._inject.extend(datagrams)

    def _run(self) -> None:
        while not self._stop.is_set():
            for data, addr in self.front.recv(0.002):
                self.client = addr
                if not self.silent:
                    self.back.send(data)
            for data, _ in self.back.recv_all():
                if not self.silent and self.client is not None:
                    for d in (self.transform(data) if self.transform else (data,)):
                        if d:
                            self.front.send(d, self.client)
            with self._lock:
                todo, self._inject = self._inject, []
            for d in todo:
                if self.client is not None:
                    self.front.send(d, self.client)

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.front.close()
        self.back.close()


def hostile_burst(rng, forger, n_oversize: int = 4, n_random: int = 8,
                  n_forged: int = 8) -> list[bytes]:
    """One burst of hostile datagrams: 64 KB of 0xFD (oversized), random bytes (≤ 2 KB:
    pass the size check, fail the decoder), frames signed with the wrong key (``forger``,
    a :class:`spider_link.codec.MavCodec` with another key)."""
    from spider_link import codec as mc

    out = [b"\xfd" * 65000] * n_oversize
    out += [rng.integers(0, 256, int(rng.integers(1, 2048)), dtype="uint8").tobytes()
            for _ in range(n_random)]
    out += [forger.encode(mc.hil_actuator_controls(0, (1, 1, 1, 1), True, False))
            for _ in range(n_forged)]
    return out

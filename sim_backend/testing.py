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

__all__ = ["PlantProcess", "parse_stats_line", "HostileProxy", "hostile_burst"]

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

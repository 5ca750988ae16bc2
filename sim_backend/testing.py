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

__all__ = ["PlantProcess", "parse_stats_line"]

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

"""Shared helpers of the end-to-end tests: a ``spider-hil serve`` subprocess from a config
text, stopping a process, waiting until a service reports ``running``."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

from bridge.api.client import CommandRejected, Vehicle, VehicleUnavailable

REPO = Path(__file__).resolve().parent.parent
EXE = [sys.executable, "-m", "spider_hil"]
GAINS = REPO / "gains" / "sched-1deg-vel.npz"


def copy_tracked_sources(dst: Path) -> Path:
    """Copy the repository's tracked (and untracked, not ignored) files to ``dst``: a clean
    source tree to build or install from, without build output or the venv."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO,
                           capture_output=True, text=True, check=True).stdout.split()
    for rel in files:
        p = REPO / rel
        if p.is_file():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(p, dst / rel)
    return dst


def bare_venv(path: Path) -> Path:
    """A new venv at ``path`` with no pip and no packages of its own; a ``.pth`` file puts
    the test environment's site-packages after its own, so third-party dependencies come
    from there (no network) while what is installed into it comes first."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(path)], check=True)
    site = next((path / "lib").glob("python3*/site-packages"))
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return path


def wait_until(cond, timeout_s: float = 10.0, what: str = "condition"):
    """Poll ``cond()`` until truthy (returned) or fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def serve(tmp: Path, config_text: str, preexec_fn=None) -> subprocess.Popen:
    """``spider-hil serve --config tmp/service.toml`` (stderr to ``tmp/serve.log``)."""
    cfg = tmp / "service.toml"
    cfg.write_text(config_text)
    log = open(tmp / "serve.log", "w")
    return subprocess.Popen([*EXE, "serve", "--config", str(cfg)], cwd=tmp, stderr=log,
                            stdout=subprocess.DEVNULL, preexec_fn=preexec_fn)


def service_config(backend: str, zport: int, extra: str = "") -> str:
    """A service config on loopback: the backend, Zenoh on ``zport``, ``extra`` TOML."""
    return (f'vehicle = "spider1"\nbackend = "{backend}"\ngains = "{GAINS}"\n'
            f'[zenoh]\nlisten = ["tcp/127.0.0.1:{zport}"]\n{extra}\n')


def stop(proc: subprocess.Popen, timeout_s: float = 20.0) -> int:
    """SIGTERM, wait, return the exit code (SIGKILL and fail if it does not exit)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise AssertionError("process did not exit on SIGTERM") from None


def wait_running(v: Vehicle, proc: subprocess.Popen, log: Path, timeout_s: float = 60.0):
    """Poll ``status`` until the service runs; fail with its log if the process exits."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, log.read_text() if log.exists() else "exited"
        try:
            if v.status(timeout_s=1.0)["running"]:
                return
        except VehicleUnavailable:
            pass
        time.sleep(0.05)
    raise AssertionError(f"service not running after {timeout_s} s")


def client_when_listening(zport: int, proc: subprocess.Popen, log: Path,
                          timeout_s: float = 60.0, vehicle: str = "spider1") -> Vehicle:
    """An open client of a service that is still starting: its Zenoh port opens before the
    service answers, and a client opened before that fails; retry until it opens (fail with
    the service's log if the process exits)."""
    deadline = time.monotonic() + timeout_s
    while True:
        assert proc.poll() is None, log.read_text() if log.exists() else "exited"
        try:
            return Vehicle(vehicle, connect=f"tcp/127.0.0.1:{zport}", timeout_s=3.0).open()
        except VehicleUnavailable:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def accepted(fn) -> bool:
    """Call a client command; True if accepted, False if rejected (for retry loops)."""
    try:
        fn()
        return True
    except CommandRejected:
        return False


def hover(v: Vehicle, altitude_m: float = 1.0, arm_timeout_s: float = 20.0) -> None:
    """Arm (retrying while the link is measured), take off, wait for HOLD."""
    deadline = time.monotonic() + arm_timeout_s
    while not accepted(v.arm):
        assert time.monotonic() < deadline, "arm not accepted"
        time.sleep(0.05)
    v.takeoff(altitude_m)
    v.wait_for_mode("HOLD", timeout_s=60)


def end(*procs: subprocess.Popen | None, sig: int = signal.SIGTERM) -> None:
    """Stop what still runs (``sig``, then SIGKILL after 30 s)."""
    for p in procs:
        if p is not None and p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

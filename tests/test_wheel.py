"""A wheel is a complete install: build it, install it (not editable) into a new venv
offline, and fly a take-off with its defaults from a folder outside the repository.

The wheel is built from a clean copy of the sources (``pip wheel --no-build-isolation
--no-index``: the test environment's setuptools, nothing fetched). The new venv has no pip
and no packages of its own; a ``.pth`` file puts the test environment's site-packages after
its own, so the third-party dependencies come from there while ``spider_hil``, ``bridge``
and the gain tables come from the installed wheel — which the test checks, since the test
environment's editable install is on that path too (its import finder is not: a ``.pth``
file in a directory added by a ``.pth`` file is not run).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import stack

from spider_hil.cli import ENTRY_POINT_GROUP, build_parser
from spider_link.udp import free_port

pytestmark = pytest.mark.timeout(180)

ROOT = Path(__file__).resolve().parent.parent


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _env() -> dict[str, str]:
    """The environment of an installed command: nothing that points into the repository."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPIDER_HIL_")}
    env.pop("PYTHONPATH", None)
    return env


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, Path]:
    """(venv, wheel): the wheel built from the tracked sources, installed into a new venv."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = stack.copy_tracked_sources(tmp / "src")
    dist = tmp / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                    "--no-build-isolation", "--no-index", "-w", str(dist), str(src)],
                   cwd=tmp, check=True, env=_env())
    (wheel,) = dist.glob("spider_hil-*.whl")
    venv = stack.bare_venv(tmp / "venv")
    # --ignore-installed: the editable install seen through deps.pth is not this venv's
    # to uninstall (pip would only say so) and must not stand in for the wheel
    subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "--no-index",
                    "--no-deps", "--ignore-installed", str(wheel)], cwd=tmp, check=True,
                   env=_env())
    return venv, wheel


def test_the_wheel_holds_every_shipped_table_and_the_verb_entry_points(installed):
    _venv, wheel = installed
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        (eps,) = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
        entry_points = z.read(eps).decode()
        shipped = sorted(p.name for p in (ROOT / "gains").glob("*.npz"))
        assert shipped, "no gain table in gains/"
        for name in shipped:
            assert hashlib.sha256(z.read(f"spider_hil/gains/{name}")).hexdigest() == \
                _sha256(ROOT / "gains" / name), name
    assert f"[{ENTRY_POINT_GROUP}]" in entry_points


def test_installed_package_is_the_wheel_and_lists_every_verb(installed, tmp_path):
    venv, _wheel = installed
    probe = ("import json, spider_hil, bridge.flight.config as c\n"
             "print(json.dumps({'core': spider_hil.__file__, 'gains': str(c.DEFAULT_GAINS)}))\n")
    out = subprocess.run([str(venv / "bin" / "python"), "-c", probe], cwd=tmp_path,
                         capture_output=True, text=True, check=True, env=_env()).stdout
    where = json.loads(out)
    site = next((venv / "lib").glob("python3*/site-packages"))
    assert Path(where["core"]).is_relative_to(site), where
    gains = Path(where["gains"])
    assert gains.is_relative_to(site / "spider_hil" / "gains"), where
    assert _sha256(gains) == _sha256(ROOT / "gains" / "sched-1deg-vel.npz")
    # the installed command offers every verb the source tree's parser has
    helped = subprocess.run([str(venv / "bin" / "spider-hil"), "--help"], cwd=tmp_path,
                            capture_output=True, text=True, check=True, env=_env()).stdout
    listed = re.findall(r"^ {4}([a-z]+)\b", helped, re.M)
    sub = next(a for a in build_parser()._actions if a.dest == "verb")
    assert listed == list(sub.choices)
    assert {"design", "sim", "plant", "serve", "cmd", "log", "lab"} <= set(listed)


def test_installed_plant_and_serve_with_defaults_fly_a_takeoff(installed, tmp_path):
    venv, _wheel = installed
    exe = str(venv / "bin" / "spider-hil")
    run = tmp_path / "run"  # outside the repository: no gains/ beside the working directory
    run.mkdir()
    env = _env()
    plant_log = run / "plant.log"
    zport = free_port("tcp")
    plant = serve = None
    try:
        with open(plant_log, "w+") as log:
            plant = subprocess.Popen([exe, "plant", "--bind", "127.0.0.1:0", "--lockstep",
                                      "--quiet"], cwd=run, env=env, stderr=log,
                                     stdout=subprocess.DEVNULL)

            def port():
                assert plant.poll() is None, plant_log.read_text()
                m = re.search(r"listening 127\.0\.0\.1:(\d+)", plant_log.read_text())
                return int(m.group(1)) if m else None

            pport = stack.wait_until(port, timeout_s=30, what="plant listening")
        serve_log = run / "serve.log"
        with open(serve_log, "w") as log:
            # the defaults but for the two addresses a parallel run must not share
            serve = subprocess.Popen([exe, "serve", "--backend",
                                      f"sim+udp://127.0.0.1:{pport}?lockstep=1",
                                      "--listen", f"tcp/127.0.0.1:{zport}"],
                                     cwd=run, env=env, stderr=log, stdout=subprocess.DEVNULL)
        with stack.client_when_listening(zport, serve, serve_log) as v:
            stack.wait_running(v, serve, serve_log)
            gains = v.status()["gains"]
            assert gains["id"] == "sched-1deg-vel", gains
            assert Path(gains["path"]).is_relative_to(venv), gains
            stack.hover(v, altitude_m=1.0)
            z = v.wait_for_state(timeout_s=10)["x"][2]
            assert z == pytest.approx(-1.0, abs=0.1)  # NED: 1 m up
            v.land()
            v.wait_for_mode("DISARMED", timeout_s=60)
        assert stack.stop(serve) == 0, serve_log.read_text()
    finally:
        stack.end(serve, plant)

"""docker/: what can be checked without a Docker engine.

The compose file parses and names the services, ports and volumes the docs promise; the
shipped service configs validate; and the image's build and run steps — the same commands —
work in a fresh venv: ``pip install .`` of the repository, then the container's own commands
(plant, ``serve --config docker/config/bridge.toml``, the health check) on loopback.
"""

from __future__ import annotations

import os
import pathlib
import re
import shlex
import subprocess
import time

import pytest
import stack
import yaml

from bridge.flight.config import load_config
from spider_link.udp import free_port

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"


def _compose() -> dict:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def _dockerfile() -> str:
    return (DOCKER / "Dockerfile").read_text()


def test_compose_names_services_ports_and_volumes():
    c = _compose()
    services = c["services"]
    assert {"plant", "bridge", "bridge-lab"} <= set(services)
    plant, bridge, lab = services["plant"], services["bridge"], services["bridge-lab"]
    # The documented host endpoint: tcp 7447 published by the bridge, on loopback only
    # (the shipped config has no users: every client would be an operator).
    assert "127.0.0.1:7447:7447" in bridge["ports"]
    # Config and logs are mounted volumes; logs in a named volume the non-root user owns.
    mounts = dict(v.split(":")[:2][::-1] for v in bridge["volumes"])
    assert mounts["/etc/spider-hil"] == "./config"
    assert mounts["/var/log/spider-hil"] in c["volumes"]
    assert "chown spider /var/log/spider-hil" in _dockerfile()
    # The plant runs in real time (no --lockstep) and binds the port the bridge talks to.
    assert plant["command"][0] == "plant" and "--lockstep" not in plant["command"]
    bind = plant["command"][plant["command"].index("--bind") + 1]
    cfg = load_config(DOCKER / "config" / "bridge.toml", env={})
    assert cfg.backend == f"sim+udp://plant:{bind.rsplit(':', 1)[1]}"
    assert bridge["depends_on"] == ["plant"] or "plant" in bridge["depends_on"]
    # The lab override: real-drone backend with host networking, behind a profile.
    assert lab["profiles"] == ["lab"] and lab["network_mode"] == "host"
    lab_cfg_path = lab["command"][lab["command"].index("--config") + 1]
    lab_cfg = load_config(DOCKER / "config" / pathlib.Path(lab_cfg_path).name, env={})
    assert lab_cfg.backend.startswith("spider+udp://192.168.1.1:")
    # Both service containers run a config that exists in docker/config.
    for svc in (bridge, lab):
        path = svc["command"][svc["command"].index("--config") + 1]
        assert (DOCKER / "config" / pathlib.Path(path).name).is_file()


def test_dockerfile_is_slim_nonroot_with_tables_and_healthcheck():
    d = _dockerfile()
    assert re.search(r"^FROM python:3\.1[1-9]-slim", d, re.M)
    assert re.search(r"^USER (?!root)\S+", d, re.M)
    assert re.search(r"^COPY gains ", d, re.M)
    assert "HEALTHCHECK" in d and '"status"' in d
    assert re.search(r"^RUN pip install --no-deps --no-build-isolation \.", d, re.M)
    # The gain table the shipped config names is copied into the image.
    cfg = load_config(DOCKER / "config" / "bridge.toml", env={})
    assert str(cfg.gains).startswith("/opt/spider-hil/gains/")
    assert (ROOT / "gains" / cfg.gains.name).is_file()


def _healthcheck_argv() -> list[str]:
    m = re.search(r'CMD \[(.*)\]\s*$', _dockerfile().split("HEALTHCHECK", 1)[1].split("\n\n")[0],
                  re.M | re.S)
    assert m, "HEALTHCHECK has no exec-form CMD"
    return [a.strip().strip('"') for a in m.group(1).split(",")]


@pytest.fixture(scope="module")
def fresh_venv(tmp_path_factory) -> pathlib.Path:
    """A new venv with the repository installed as the Dockerfile does (``pip install .``).

    The image's third-party dependencies come from PyPI there; here they are taken from the
    test run's environment (a ``.pth`` file) so the test needs no network, and the package
    itself is installed — not linked — from a clean copy of the tracked sources.
    """
    tmp = tmp_path_factory.mktemp("image")
    src = stack.copy_tracked_sources(tmp / "src")
    venv = stack.bare_venv(tmp / "venv")
    # The Dockerfile's install step, without dependency resolution (no network here).
    subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "--no-deps",
                    "--no-build-isolation", "."], cwd=src, check=True)
    return venv


@pytest.mark.realtime
def test_image_install_and_run_steps_work_in_a_fresh_venv(fresh_venv, tmp_path):
    exe = fresh_venv / "bin" / "spider-hil"
    assert exe.is_file()
    src = fresh_venv.parent / "src"
    c = _compose()
    udp, tcp = free_port("udp"), free_port("tcp")
    plant_argv = [a if not a.startswith("0.0.0.0:") else f"127.0.0.1:{udp}"
                  for a in c["services"]["plant"]["command"]]
    serve_argv = c["services"]["bridge"]["command"]
    cfg_file = DOCKER / "config" / pathlib.Path(serve_argv[serve_argv.index("--config") + 1]).name
    serve_argv = [a if a != serve_argv[serve_argv.index("--config") + 1] else str(cfg_file)
                  for a in serve_argv]
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    # What differs between the container and loopback: host names, paths inside the image.
    env.update({
        "SPIDER_HIL_BACKEND": f"sim+udp://127.0.0.1:{udp}",
        "SPIDER_HIL_ZENOH__LISTEN": f'["tcp/127.0.0.1:{tcp}"]',
        "SPIDER_HIL_GAINS": str(src / "gains" / "sched-1deg-vel.npz"),
        "SPIDER_HIL_RECORDER__DIRECTORY": str(tmp_path / "flights"),
    })
    procs = []
    try:
        procs.append(subprocess.Popen([str(exe), *plant_argv], cwd=tmp_path, env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
        procs.append(subprocess.Popen([str(exe), *serve_argv], cwd=tmp_path, env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
        health = _healthcheck_argv()
        health = [a if not a.startswith("tcp/127.0.0.1:") else f"tcp/127.0.0.1:{tcp}"
                  for a in health]
        assert health[0] == "spider-hil"
        deadline = time.monotonic() + 60.0
        last = None
        while time.monotonic() < deadline:
            for p in procs:
                assert p.poll() is None, p.stderr.read().decode(errors="replace")
            last = subprocess.run([str(exe), *health[1:]], cwd=tmp_path, env=env,
                                  capture_output=True, text=True, timeout=30)
            if last.returncode == 0:
                break
            time.sleep(0.5)  # retry interval of a health check, not a wait for a result
        assert last is not None and last.returncode == 0, (shlex.join(health), last.stdout,
                                                            last.stderr)
        assert "DISARMED" in last.stdout
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _lock() -> dict[str, list[tuple[str, str, list[str]]]]:
    """docker/requirements.lock as {name: [(version, marker, hashes)]}."""
    text = (DOCKER / "requirements.lock").read_text()
    out: dict[str, list] = {}
    for block in re.split(r"\n(?=[A-Za-z0-9])", text):
        m = re.match(r"([A-Za-z0-9_.-]+)==([^ ;\\\n]+)\s*(?:;\s*([^\\\n]+))?", block)
        if not m:
            continue
        hashes = re.findall(r"--hash=sha256:([0-9a-f]{64})", block)
        out.setdefault(m.group(1).lower().replace("_", "-"), []).append(
            (m.group(2), (m.group(3) or "").strip(), hashes))
    return out


def test_image_installs_a_hashed_lock_that_satisfies_pyproject():
    """The image pins every dependency with hashes, and the pins are inside our ranges."""
    import tomllib

    from packaging.markers import Marker
    from packaging.requirements import Requirement
    from packaging.version import Version

    d = _dockerfile()
    # The lock goes in first, hash-checked, with no resolution of anything else; then the
    # package alone, built by the locked setuptools.
    lock_step = re.search(r"^RUN pip install --require-hashes --no-deps -r (\S+)", d, re.M)
    pkg_step = re.search(r"^RUN pip install --no-deps --no-build-isolation \.", d, re.M)
    assert lock_step and pkg_step and lock_step.start() < pkg_step.start()
    assert "COPY docker/requirements.lock " + lock_step.group(1) in d
    lock = _lock()
    assert lock, "empty lock"
    for name, pins in lock.items():
        for version, _marker, hashes in pins:
            assert hashes, f"{name}=={version} has no hash"
    py311 = {"python_version": "3.11", "python_full_version": "3.11.9",
             "sys_platform": "linux", "platform_system": "Linux",
             "platform_machine": "x86_64", "implementation_name": "cpython",
             "platform_python_implementation": "CPython", "os_name": "posix"}

    def pinned(req: Requirement) -> Version:
        pins = [v for v, mk, _ in lock.get(req.name.lower().replace("_", "-"), [])
                if not mk or Marker(mk).evaluate(py311)]
        assert len(pins) == 1, f"{req.name}: {len(pins)} pins for CPython 3.11 on Linux"
        return Version(pins[0])

    proj = tomllib.loads((ROOT / "pyproject.toml").read_text())
    reqs = [Requirement(r) for r in proj["project"]["dependencies"]]
    reqs += [Requirement(r) for r in proj["build-system"]["requires"]]
    for req in reqs:
        v = pinned(req)
        assert req.specifier.contains(v, prereleases=True), f"lock has {req.name} {v}, " \
            f"outside pyproject's {req.specifier}: run `make lock`"


def test_compose_gives_the_nonroot_user_real_time_and_a_cgroup_v1_override():
    c = _compose()
    for name in ("plant", "bridge", "bridge-lab"):
        svc = c["services"][name]
        # the image's user is not root: RLIMIT_RTPRIO, not cap_add, allows SCHED_FIFO
        assert svc["ulimits"]["rtprio"] == 99, name
    over = yaml.safe_load((DOCKER / "compose.rt-cgroupv1.yaml").read_text())
    assert set(over["services"]) == {"plant", "bridge", "bridge-lab"}
    for svc in over["services"].values():
        assert 0 < svc["cpu_rt_runtime"] < 1_000_000
    # the default compose file must still start on cgroup v2 (no rt budget there)
    assert all("cpu_rt_runtime" not in s for s in c["services"].values())


def test_secrets_never_reach_git_or_the_image():
    """Keys and users files are ignored by git and docker, and the image copies only the
    two service configs (a key dropped into docker/config stays out)."""
    for path in ("docker/config/drone.key", "docker/config/users.txt", "link.key",
                 "gains/users-lab.txt"):
        r = subprocess.run(["git", "check-ignore", "-q", path], cwd=ROOT)
        assert r.returncode == 0, f"{path} is not git-ignored"
    r = subprocess.run(["git", "check-ignore", "-q", "docker/config/users.txt.example"],
                       cwd=ROOT)
    assert r.returncode == 1  # the template is tracked
    ignore = (ROOT / ".dockerignore").read_text().split()
    assert "**/*.key" in ignore and "**/users*.txt" in ignore
    d = _dockerfile()
    copies = re.findall(r"^COPY (.+)$", d, re.M)
    assert not any(re.search(r"docker/config\s|docker/config$|\.key|users", c) for c in copies)
    assert any("docker/config/bridge.toml" in c for c in copies)

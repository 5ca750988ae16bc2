"""Roles, usrpwd authentication and the generated access-control policy, over real zenoh.

An observer's kill/arm/setpoint must have no effect on the vehicle (the policy drops them
before they reach the service); a wrong password must fail with a clear error, in client
mode and in peer mode (where zenoh alone would open silently with zero peers).

Behind the edge is the real FlightService on a lockstep plant (tests/service_fixtures.py):
what reached it is read from its command counters, ``status.setpoints`` and its mode.
"""

from __future__ import annotations

import json

import pytest
import service_fixtures as sf
from test_zenoh_server import free_port, make_config, wait_until

from bridge.api.client import AccessDenied, AuthenticationFailed, Vehicle
from bridge.api.security import (
    Roles,
    SecurityError,
    access_control_policy,
    read_dictionary,
    server_auth,
)
from bridge.api.server import ZenohServer
from bridge.flight.config import load_config

pytestmark = pytest.mark.timeout(90)

# the module's plant and service (tests/service_fixtures.py)
plant_vehicles, service, settled = sf.plant_vehicles, sf.service, sf.settled


@pytest.fixture
def secured(tmp_path, settled):
    users = tmp_path / "users.txt"
    users.write_text("# lab identities\nalice:op-secret\nbob:obs-secret\n")
    port = free_port()
    cfg = make_config(port, users_file=str(users),
                      users=[{"name": "alice", "role": "operator"},
                             {"name": "bob", "role": "observer"}])
    server = ZenohServer(settled, cfg)
    server.start()
    try:
        yield settled, f"tcp/127.0.0.1:{port}"
    finally:
        server.stop()


def test_observer_commands_have_no_effect(secured):
    svc, ep = secured
    before = sf.counts(svc)
    with Vehicle("spider1", connect=ep, timeout_s=2.0, user="bob", password="obs-secret") as obs, \
            Vehicle("spider1", connect=ep, timeout_s=5.0, user="alice",
                    password="op-secret") as op:
        # The observer reads status, schema, liveliness and telemetry ...
        assert obs.status()["mode"] == "DISARMED"
        assert "arm" in obs.schema()
        assert obs.alive()
        # ... but its commands are dropped by the policy: no reply, state unchanged.
        with pytest.raises(AccessDenied, match="access denied for user 'bob'"):
            obs.arm()
        with pytest.raises(AccessDenied):
            obs.kill()
        assert sf.counts(svc) == before  # none reached the service, not even refused
        assert op.status()["mode"] == "DISARMED"
        # The operator may command; the observer sees the result in its status ...
        assert op.arm()["ok"]
        assert obs.status()["mode"] == "ARMED"
        # ... and in its telemetry
        assert wait_until(lambda: (s := obs.latest_state()) and s["mode"] == "ARMED" and s,
                          what="observer telemetry")["mode"] == "ARMED"
        assert op.takeoff(1.0)["ok"]
        op.wait_for_mode("HOLD", timeout_s=30.0)
        # The operator's setpoint arrives; the observer's (sent first) never does: the
        # service would refuse it (outside the geofence) and count it in setpoints.rejected.
        obs.send_setpoint(x_m=9.0, y_m=9.0, z_m=-1.0)
        # a query after the put, on the same link: answered once the put was handled
        assert obs.status()["zenoh"]["setpoints"] == 0  # the edge never saw it
        wait_until(lambda: (op.send_setpoint(x_m=0.3, y_m=0.0, z_m=-1.0),
                            svc.status()["setpoints"]["applied"])[1], what="operator setpoint")
        assert svc.status()["setpoints"]["rejected"] == 0
        with pytest.raises(AccessDenied):
            obs.kill()
        assert op.status()["mode"] in ("HOLD", "TRACKING")  # flying on: the kill never came
        assert sf.counts(svc) == (before[0] + 2, before[1])  # arm, takeoff: the operator's


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_wrong_password_fails_clearly(secured, mode):
    _svc, ep = secured
    with pytest.raises(AuthenticationFailed, match=f"{ep}.*user 'alice'.*wrong user or password"):
        Vehicle("spider1", connect=ep, timeout_s=1.0, user="alice", password="nope",
                mode=mode).open()
    with pytest.raises(AuthenticationFailed, match="no credentials"):
        Vehicle("spider1", connect=ep, timeout_s=1.0, mode=mode).open()
    # and the right password, same mode, works
    with Vehicle("spider1", connect=ep, timeout_s=5.0, user="alice", password="op-secret",
                 mode=mode) as v:
        assert v.arm()["ok"]


def test_inline_passwords_and_default_role(tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("carol:c-pw\n")
    cfg = make_config(free_port(), users_file=str(users),
                      users=[{"name": "dave", "password": "d-pw", "role": "operator"}])
    auth = server_auth(cfg.zenoh)
    try:
        assert auth.roles == Roles(operators=("dave",), observers=("carol",))
        assert read_dictionary(auth.dictionary_file) == {"carol": "c-pw", "dave": "d-pw"}
        assert (auth.dictionary_file.stat().st_mode & 0o077) == 0  # private
        assert str(auth.dictionary_file).startswith("/proc/")  # in memory, not on disk
    finally:
        auth.cleanup()
    assert not auth.dictionary_file.exists()
    assert server_auth(load_config(None, env={}).zenoh) is None  # no users: no auth


def test_security_errors_are_clear(tmp_path):
    bad = tmp_path / "users.txt"
    bad.write_text("alice\n")
    with pytest.raises(SecurityError, match="users.txt:1: expected 'user:password'"):
        read_dictionary(bad)
    cfg = make_config(free_port(), users=[{"name": "erin", "role": "operator"}])
    with pytest.raises(SecurityError, match="user 'erin' has no password"):
        server_auth(cfg.zenoh)
    with pytest.raises(SecurityError, match="cannot read"):
        read_dictionary(tmp_path / "missing.txt")


def test_policy_shape():
    pol = access_control_policy(Roles(operators=("a",), observers=("b",), services=("s",)),
                                "spider/spider1")
    assert pol["default_permission"] == "deny"
    by_id = {p["id"]: p for p in pol["policies"]}
    assert "command" in by_id["operators"]["rules"] and "setpoint" in by_id["operators"]["rules"]
    assert "command" not in by_id["observers"]["rules"]
    rules = {r["id"]: r for r in pol["rules"]}
    assert rules["command"]["key_exprs"] == ["spider/spider1/cmd/**"]
    # readers can never publish into the vehicle's namespace (no ingress put)
    assert rules["read_ingress"]["messages"].count("put") == 0


def _make_certs(d):
    """A CA and a server certificate for localhost/127.0.0.1 (openssl CLI)."""
    import subprocess

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=60)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
        "-days", "2", "-subj", "/CN=spider-test-ca")
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "srv.key", "-out", "srv.csr",
        "-subj", "/CN=localhost")
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run("x509", "-req", "-in", "srv.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
        "-CAcreateserial", "-out", "srv.pem", "-days", "2", "-extfile", "ext.cnf")
    return d / "ca.pem", d / "srv.pem", d / "srv.key"


def test_tls_with_usrpwd(tmp_path, settled):
    ca, cert, key = _make_certs(tmp_path)
    (tmp_path / "users.txt").write_text("alice:op-secret\n")
    port = free_port()
    cfg = load_config(None, env={}, overrides={"zenoh": {
        "listen": [f"tls/localhost:{port}"], "users_file": str(tmp_path / "users.txt"),
        "users": [{"name": "alice", "role": "operator"}],
        "tls": {"root_ca_certificate": str(ca), "listen_certificate": str(cert),
                "listen_private_key": str(key)}}})
    svc = settled
    before = sf.counts(svc)
    server = ZenohServer(svc, cfg).start()
    try:
        ep = f"tls/localhost:{port}"
        with Vehicle("spider1", connect=ep, timeout_s=5.0, user="alice",
                     password="op-secret", tls_root_ca=ca) as v:
            assert v.arm()["ok"]
        # a client that does not trust the CA cannot connect, and is told why
        with pytest.raises(AuthenticationFailed, match="TLS not trusted"):
            Vehicle("spider1", connect=ep, timeout_s=1.0, user="alice",
                    password="op-secret").open()
        assert sf.counts(svc) == (before[0] + 1, before[1]) and svc.mode == "ARMED"
    finally:
        server.stop()


@pytest.mark.safety  # docs/lab-guide.md §7, "Where each row is proved"
def test_an_operator_cannot_answer_or_swallow_another_operators_kill(secured):
    """A rogue operator declares queryables on cmd/** on the service's session: the policy
    drops the declaration, so every kill reaches the service and is answered by it."""
    svc, ep = secured
    with Vehicle("spider1", connect=ep, timeout_s=5.0, user="alice",
                 password="op-secret") as rogue, \
            Vehicle("spider1", connect=ep, timeout_s=5.0, user="alice",
                    password="op-secret") as op:
        sf.hover(op)  # the kill matters in the air
        before = sf.counts(svc)
        answered = []

        def fake(query):
            answered.append(str(query.key_expr))
            query.reply(str(query.key_expr), b'{"ok": true, "mode": "FAKE"}')
        decls = [rogue.session.declare_queryable("spider/spider1/cmd/kill", fake),
                 rogue.session.declare_queryable("spider/spider1/cmd/**", fake),
                 rogue.session.declare_queryable("spider/spider1/status", fake)]
        try:
            for _ in range(5):
                r = op.kill()
                assert r["ok"] and r.get("mode") != "FAKE", r
            st = op.status()
            assert st["mode"] == "KILLED" and svc.mode == "KILLED"
            assert st["supervisor"]["motors"] == "OFF"
            assert answered == []
            # all five reached the service and were accepted by it
            assert sf.counts(svc) == (before[0] + 5, before[1])
        finally:
            for d in decls:
                d.undeclare()


def test_cli_takes_no_password_on_the_command_line_but_from_a_file(secured, tmp_path):
    import subprocess
    import sys

    svc, ep = secured
    exe = [sys.executable, "-m", "spider_hil", "cmd", "--connect", ep, "--user", "alice"]
    r = subprocess.run([*exe, "--password", "op-secret", "status"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "--password is not accepted" in r.stderr
    assert "--password-file" in r.stderr
    pw = tmp_path / "alice.pw"
    pw.write_text("op-secret\n")
    pw.chmod(0o600)
    r = subprocess.run([*exe, "--password-file", str(pw), "status"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["mode"] == "DISARMED"


def test_the_merged_users_file_never_touches_the_disk_even_after_sigkill(tmp_path):
    """The service hands zenoh a merged ``user:password`` dictionary: in memory (memfd),
    so a SIGKILL leaves no plaintext behind (it left a temp file before)."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from sim_backend.testing import PlantProcess

    repo = Path(__file__).resolve().parent.parent
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    (tmp_path / "users.txt").write_text("alice:op-secret\n")
    with PlantProcess(["--lockstep", "--quiet"]) as plant:
        h, p = plant.addresses[0]
        zport = free_port()
        cfg = tmp_path / "svc.toml"
        cfg.write_text(f"""
backend = "sim+udp://{h}:{p}?lockstep=1"
gains = "{repo / 'gains' / 'sched-1deg-vel.npz'}"
[zenoh]
listen = ["tcp/127.0.0.1:{zport}"]
users_file = "users.txt"
users = [{{name = "alice", role = "operator"}}]
""")
        env = dict(os.environ, TMPDIR=str(tmpdir))
        serve = subprocess.Popen([sys.executable, "-m", "spider_hil", "serve", "--config",
                                  str(cfg)], cwd=tmp_path, env=env, stderr=subprocess.PIPE,
                                 stdout=subprocess.DEVNULL)
        try:
            def ready():
                assert serve.poll() is None, serve.stderr.read().decode()
                try:
                    with Vehicle("spider1", connect=f"tcp/127.0.0.1:{zport}", timeout_s=1.0,
                                 user="alice", password="op-secret") as v:
                        return v.status()["running"]
                except Exception:  # noqa: BLE001 - not up yet
                    return False
            wait_until(ready, timeout_s=60, what="authenticated service")
            leaks = [f for f in tmpdir.iterdir()] + list(Path("/tmp").glob(
                f"spider-hil-users-*{serve.pid}*"))
            assert leaks == []
            serve.send_signal(signal.SIGKILL)
            serve.wait(10)
        finally:
            if serve.poll() is None:
                serve.kill()
                serve.wait()
    assert list(tmpdir.iterdir()) == []
    assert not any("op-secret" in f.read_text(errors="ignore")
                   for f in tmp_path.rglob("*") if f.is_file() and f.name != "users.txt")

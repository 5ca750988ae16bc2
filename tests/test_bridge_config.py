"""Service configuration (TOML + env + overrides) and command payload validation."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bridge.flight.commands import COMMAND_MODELS, CommandError, command_schemas, parse_payload
from bridge.flight.config import ConfigError, ServiceConfig, load_config

ROOT = Path(__file__).resolve().parent.parent


def test_defaults_are_valid_and_safe():
    cfg = load_config(None, env={})
    assert isinstance(cfg, ServiceConfig)
    assert cfg.zenoh.multicast_scouting is False and cfg.zenoh.gossip_scouting is False
    assert cfg.telemetry.state_hz == 50 and cfg.controller.form in ("thesis", "feedforward")
    assert cfg.gains.name == "sched-1deg-vel.npz"


def test_example_config_loads():
    cfg = load_config(ROOT / "config" / "example.toml", env={})
    assert cfg.vehicle == "spider1"
    assert cfg.backend.startswith("sim+udp://")
    assert cfg.gains.is_absolute() and cfg.gains.exists()


def test_file_env_and_overrides_precedence(tmp_path):
    f = tmp_path / "svc.toml"
    f.write_text('vehicle = "alpha"\ngains = "tables/g.npz"\n'
                 '[safety]\nmax_tilt_rad = 0.4\nlink_timeout_s = 0.3\n'
                 '[recorder]\ndirectory = "flights"\n')
    env = {"SPIDER_HIL_SAFETY__MAX_TILT_RAD": "0.5", "SPIDER_HIL_VEHICLE": "beta",
           "SPIDER_HIL_ZENOH__LISTEN": '["tcp/127.0.0.1:7450"]', "SPIDER_HIL_KEYFILE": "x",
           "HOME": "/root"}
    cfg = load_config(f, overrides={"safety.link_timeout_s": 0.5, "backend": None}, env=env)
    assert cfg.vehicle == "beta"  # env beats the file
    assert cfg.safety.max_tilt_rad == 0.5
    assert cfg.safety.link_timeout_s == 0.5  # overrides beat everything
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:7450"]
    assert cfg.gains == tmp_path / "tables" / "g.npz"  # relative to the file
    assert cfg.recorder.directory == tmp_path / "flights"
    cfg2 = load_config(f, overrides={"safety": {"max_tilt_rad": 0.3}}, env={})
    assert cfg2.safety.max_tilt_rad == 0.3 and cfg2.safety.link_timeout_s == 0.3


@pytest.mark.parametrize("text,field", [
    ("[safety]\nmax_tilt_rad = -1.0\n", "safety.max_tilt_rad"),
    ("[safety]\nwhatever = 1\n", "safety.whatever"),
    ("[telemetry]\nstate_hz = 500\n", "telemetry.state_hz"),
    ('[controller]\nform = "pid"\n', "controller.form"),
    ('[zenoh]\nlisten = ["127.0.0.1:7447"]\n', "zenoh.listen"),
    ("[safety]\ngeofence_min_ned_m = [1.0, -5.0, -4.0]\ngeofence_max_ned_m = [0.0, 5.0, 0.5]\n",
     "safety"),
    ('backend = "no-scheme"\n', "backend"),
    ('vehicle = "a/b"\n', "vehicle"),
    ("[nonsense]\nx = 1\n", "nonsense"),
])
def test_invalid_file_names_the_field(tmp_path, text, field):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_config(f, env={})
    msg = str(ei.value)
    assert f"{field}:" in msg or f"{field}." in msg, msg
    assert str(f) in msg


def test_bad_env_value_names_the_field():
    with pytest.raises(ConfigError, match=r"safety\.link_timeout_s:"):
        load_config(None, env={"SPIDER_HIL_SAFETY__LINK_TIMEOUT_S": "soon"})
    with pytest.raises(ConfigError, match=r"safety\.no_such_field"):
        load_config(None, env={"SPIDER_HIL_SAFETY__NO_SUCH_FIELD": "1"})


def test_toml_syntax_error_and_missing_file(tmp_path):
    f = tmp_path / "x.toml"
    f.write_text("vehicle = \n")
    with pytest.raises(ConfigError, match="TOML syntax error"):
        load_config(f, env={})
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml", env={})


# -- command payloads -------------------------------------------------------------------------
def test_empty_payload_is_empty_object():
    for raw in (None, b"", "", "  ", "{}"):
        assert parse_payload("arm", raw) == COMMAND_MODELS["arm"]()
    assert parse_payload("takeoff", b"").altitude_m == 1.0


@pytest.mark.parametrize("verb,raw,field,needle", [
    ("takeoff", b'{"altitude_m": NaN}', "altitude_m", "finite"),
    ("takeoff", b'{"altitude_m": Infinity}', "altitude_m", "finite"),
    ("takeoff", b'{"altitude_m": 1e999}', "altitude_m", "finite"),
    ("takeoff", b'{"altitude_m": "2"}', "altitude_m", "valid number"),
    ("takeoff", b'{"altitude_m": true}', "altitude_m", "valid number"),
    ("takeoff", b'{"altitude_m": 2, "speed": 1}', "speed", "unknown field"),
    ("goto", b'{"x_m": 1, "y_m": 2}', "z_m", "required"),
    ("arm", b"[1, 2]", None, "JSON object"),
    ("arm", b"{not json", None, "malformed JSON"),
    ("arm", b"\xff\xfe", None, "UTF-8"),
    ("arm", b"{" + b'"a":1,' * 1000 + b"}", None, "too large"),
    ("trajectory", b'{"kind": "spiral"}', "kind", "unknown trajectory kind"),
    ("trajectory", b'{"ax_m": 2}', "kind", "missing"),
    ("trajectory", b'{"kind": "figure8", "ax_m": -2}', "ax_m", "greater than 0"),
    ("trajectory", b'{"kind": "figure8", "period": 3}', "period", "unknown field"),
    ("setpoint", {"x_m": float("nan"), "y_m": 0, "z_m": -1}, "x_m", "finite"),
    ("nope", b"{}", "verb", "unknown command"),
])
def test_bad_payloads_are_refused_with_reason(verb, raw, field, needle):
    with pytest.raises(CommandError) as ei:
        parse_payload(verb, raw)
    assert ei.value.field == field
    assert needle in ei.value.error
    reply = ei.value.as_reply()
    assert reply["ok"] is False and reply["field"] == field


def test_good_payloads():
    g = parse_payload("goto", '{"x_m": 1, "y_m": -1, "z_m": -1.5, "yaw_rad": 0.5}')
    assert (g.x_m, g.y_m, g.z_m, g.yaw_rad, g.duration_s) == (1.0, -1.0, -1.5, 0.5, None)
    t = parse_payload("trajectory", {"kind": "figure8", "ax_m": 2, "ay_m": 2, "period_s": 10,
                                     "duration_s": 62.8})
    assert t.spec.kind == "figure8" and t.spec.duration_s == 62.8
    assert parse_payload("gains", {"path": "gains/exact.npz"}).path == "gains/exact.npz"


def test_schemas_cover_every_command_and_are_json():
    s = command_schemas()
    assert set(s) == set(COMMAND_MODELS)
    kinds = {o["properties"]["kind"]["const"] for o in s["trajectory"]["oneOf"]}
    assert kinds == {"step", "figure8", "helix", "lemniscate", "ident"}
    assert "altitude_m" in s["takeoff"]["properties"]
    json.dumps(s)


ROOT = Path(__file__).resolve().parents[1]
SPIDER = "spider+udp://192.168.1.1:14560?sign=/etc/spider-hil/drone.key"
_USERS = {"zenoh.users": [{"name": "pilot", "password": "pw", "role": "operator"}]}


def test_real_drone_flight_time_must_land_inside_the_relays_cap():
    """The relay cuts the motors 20 s after arming: the service's max flight time plus the
    worst landing (from the geofence ceiling) must fit, or the config is refused."""
    with pytest.raises(ConfigError) as ei:
        load_config(None, {"backend": SPIDER, "safety.max_flight_time_s": 20.0, **_USERS},
                    env={})
    msg = str(ei.value)
    assert "max_flight_time_s 20 s cannot land in time" in msg
    assert "10.7 s" in msg and "at most 9.3 s" in msg  # (4 + 0.15) / 0.4 + 0.3 = 10.675
    # unset: derived, the longest flight that still lands (floored to 0.1 s)
    cfg = load_config(None, {"backend": SPIDER, **_USERS}, env={})
    s = cfg.safety
    assert s.max_flight_time_s == pytest.approx(9.3)
    assert s.max_flight_time_s + s.landing_time_s() <= 20.0
    # the software plant has no such cap: the default stays
    assert load_config(None, {}, env={}).safety.max_flight_time_s == 600.0
    # a lower ceiling leaves more flight time
    cfg = load_config(None, {"backend": SPIDER, "safety.geofence_min_ned_m": [-2, -2, -2.5],
                             "safety.max_flight_time_s": 13.0, **_USERS}, env={})
    assert cfg.safety.max_flight_time_s == 13.0


def test_lab_config_lands_inside_the_relays_cap():
    cfg = load_config(ROOT / "docker" / "config" / "bridge-lab.toml", env={})
    s = cfg.safety
    assert cfg.backend.startswith("spider+udp://")
    assert s.max_flight_time_s + s.landing_time_s() <= 20.0


def test_real_drone_backend_refuses_to_start_without_authentication():
    with pytest.raises(ConfigError) as ei:
        load_config(None, {"backend": SPIDER}, env={})
    assert "needs Zenoh authentication" in str(ei.value) and "insecure = true" in str(ei.value)
    # explicit opt-out accepted (serve then warns loudly); the software plant needs none
    assert load_config(None, {"backend": SPIDER, "zenoh.insecure": True}, env={}).zenoh.insecure
    load_config(None, {"backend": "spider+udp://127.0.0.1:14560?unsigned=1"}, env={})
    # the lab config ships with users (the file itself is mounted, never in git)
    lab = load_config(ROOT / "docker" / "config" / "bridge-lab.toml", env={})
    assert lab.zenoh.users and lab.zenoh.users_file is not None and not lab.zenoh.insecure
    assert any(u.role == "operator" for u in lab.zenoh.users)


def test_a_service_identity_must_be_scoped_to_a_vehicle():
    with pytest.raises(ConfigError, match="needs vehicle"):
        load_config(None, {"zenoh.users": [{"name": "s", "password": "p",
                                            "role": "service"}]}, env={})
    with pytest.raises(ConfigError, match="applies to role"):
        load_config(None, {"zenoh.users": [{"name": "o", "password": "p", "role": "operator",
                                            "vehicle": "spider1"}]}, env={})


def test_connecting_to_a_router_listens_on_nothing_unless_told():
    """Several services on one machine behind a router: no default 7447 listener each."""
    alone = load_config(None, {}, env={}).zenoh
    assert alone.listen == ["tcp/127.0.0.1:7447"]
    behind = load_config(None, {"zenoh.connect": ["tcp/127.0.0.1:7448"]}, env={}).zenoh
    assert behind.listen == [] and behind.connect == ["tcp/127.0.0.1:7448"]
    both = load_config(None, {"zenoh.connect": ["tcp/127.0.0.1:7448"],
                              "zenoh.listen": ["tcp/127.0.0.1:7449"]}, env={}).zenoh
    assert both.listen == ["tcp/127.0.0.1:7449"]
    env = load_config(None, {}, env={"SPIDER_HIL_ZENOH__CONNECT": '["tcp/127.0.0.1:7448"]'})
    assert env.zenoh.listen == []

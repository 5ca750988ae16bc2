"""The ``design`` and ``gains`` verbs of the ``spider-hil`` command line."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from spider_hil.cli import main
from spider_hil.gaintable import load_table

GAINS = Path(__file__).resolve().parent.parent / "gains"


def test_design_json_has_the_required_fields(capsys):
    assert main(["design", "--preset", "step-4", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("delta1", "delta2", "spectral_radius", "ugm_db", "lgm_db", "pm_deg"):
        assert isinstance(out[key], float), key
    assert np.array(out["K1"]).shape == (4, 12) and np.array(out["K2"]).shape == (4, 4)
    assert 0 < out["spectral_radius"] < 1 and 0 < out["delta1"] < 1 < out["ugm_db"]
    assert out["psi_rad"] == pytest.approx(math.pi / 6)


def test_design_overrides_psi_q_r(capsys):
    q = ",".join(["0"] * 12 + ["1e6", "1e6", "1e8", "1e8"])
    assert main(["design", "--preset", "step-1", "--psi", "1.0", "--q", q, "--r",
                 "0.001,0.001,0.001,0.001", "--json"]) == 0
    a = json.loads(capsys.readouterr().out)
    assert main(["design", "--preset", "schedule", "--psi", "1.0", "--json"]) == 0
    b = json.loads(capsys.readouterr().out)
    assert a["psi_rad"] == 1.0 and a["q_diag"][12] == 1e6
    # same weights and yaw → same gains; position differs not (both (2, 2, −2))
    assert np.allclose(a["K1"], b["K1"]) and a["delta1"] == pytest.approx(b["delta1"])


def test_design_text_summary(capsys):
    assert main(["design", "--preset", "step-4"]) == 0
    out = capsys.readouterr().out
    for word in ("spectral radius", "δ1", "δ2", "UGM", "LGM", "PM", "K1 ="):
        assert word in out


@pytest.mark.parametrize("args,msg", [
    (["--q", "1,2,3"], "--q needs 16"),
    (["--r", "1,2,x,4"], "--r entry 3 is not a number"),
    (["--r", "1,0,1,1"], "--r entry 2 must be > 0"),
    (["--q=" + ",".join(["-1"] + ["0"] * 15)], "--q entry 1 must be ≥ 0"),
    (["--q", ",".join(["nan"] + ["0"] * 15)], "must be finite"),
    (["--preset", "step-9"], "unknown preset 'step-9'"),
    (["--q", ",".join(["0"] * 16)], "design failed"),
])
def test_design_bad_input_is_one_clear_line(capsys, args, msg):
    assert main(["design", *args]) == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err and err.count("\n") == 1


def test_gains_build_and_show(tmp_path, capsys):
    spec = tmp_path / "mine.toml"
    shutil.copy(GAINS / "sched-pi3-vel.toml", spec)
    spec.write_text(spec.read_text().replace('name = "sched-pi3-vel"', 'name = "mine"'))
    assert main(["gains", "build", str(spec), "--no-progress"]) == 0
    assert "wrote" in capsys.readouterr().out
    built = load_table(tmp_path / "mine.npz")
    assert built.n_points == 6 and built.table_id == "mine"
    out = tmp_path / "other.npz"
    assert main(["gains", "build", str(spec), "-o", str(out), "--no-progress"]) == 0
    assert load_table(out).sha256 == built.sha256
    capsys.readouterr()
    assert main(["gains", "show", str(out)]) == 0
    text = capsys.readouterr().out
    assert "6 points" in text and "60°" in text and built.sha256 in text
    assert "UGM" in text and "PM" in text and "δ1, δ2" in text
    assert main(["gains", "show", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["n_points"] == 6 and s["delta1_min"] == pytest.approx(float(built.delta1.min()))


def test_gains_build_refuses_unstable_table_and_writes_nothing(tmp_path, capsys):
    spec = tmp_path / "two.toml"
    spec.write_text((GAINS / "sched-pi3.toml").read_text()
                    .replace('spacing = "pi/3"', 'spacing = "pi/1"')
                    .replace('name = "sched-pi3"', 'name = "two"'))
    assert main(["gains", "build", str(spec), "--no-progress"]) == 2
    assert "unstable" in capsys.readouterr().err
    assert not (tmp_path / "two.npz").exists()


def test_gains_errors(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("spacing = 'pi/7.5'\n")
    assert main(["gains", "build", str(bad)]) == 2
    assert "invalid spec" in capsys.readouterr().err
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"\x00" * 10)
    assert main(["gains", "show", str(junk)]) == 2
    assert "not a gain table" in capsys.readouterr().err
    assert main(["gains", "show", str(tmp_path / "nope.npz")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_console_script_shows_a_shipped_table():
    exe = Path(sys.executable).with_name("spider-hil")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "spider_hil"]
    res = subprocess.run([*cmd, "gains", "show", str(GAINS / "sched-1deg-vel.npz")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "360 points" in res.stdout and "Δ = 1°" in res.stdout

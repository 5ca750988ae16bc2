"""The thesis's runs as named scenarios: each stays in its sane envelope; the ``sim`` verb."""

import json
import math

import numpy as np
import pytest

from spider_hil.cli import main
from spider_hil.metrics import tracking_metrics
from spider_hil.scenarios import SCENARIOS, get_scenario, load_schedule, run_scenario


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_scenario_stays_in_its_envelope(name):
    sc = SCENARIOS[name]
    res = run_scenario(name)
    m = tracking_metrics(res)
    assert sc.check(m, res) == [], name
    assert res.t[-1] == pytest.approx(sc.duration_s - res.t[1], abs=1e-9)
    if name.startswith("step-"):
        # the thesis step: lifts off from the origin and settles at (2, 2, −2, π/6)
        assert all(v is not None for v in m["settling_s"].values())
        assert res.x_final[5] % (2 * math.pi) == pytest.approx(math.pi / 6, abs=0.01)
    else:
        assert m["saturation_s"] == 0.0


def test_figure8_scenario_in_the_thesis_form_lags_but_stays_sane():
    res = run_scenario("figure8-pi3", form="thesis")
    m = tracking_metrics(res)
    assert m["finite"] and m["saturation_s"] == 0.0
    assert 0.3 < m["rms_xy_m"] < 1.5  # integrators alone lag the moving reference
    assert m["max_tilt_rad"] < 0.3


def test_unknown_names_are_refused():
    with pytest.raises(ValueError, match="known: step-1"):
        get_scenario("loop-the-loop")
    with pytest.raises(ValueError, match="unknown gain table"):
        load_schedule("sched-pi7")


def _run_cli(capsys, *argv):
    rc = main(["sim", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_json_has_the_documented_keys(capsys):
    rc, out, _ = _run_cli(capsys, "--trajectory", "figure8", "--duration", "90",
                          "--gains", "gains/exact-vel.npz", "--json")
    assert rc == 0
    m = json.loads(out)
    for key in ("rms_xy_m", "max_xy_m", "rms_z_m", "rms_yaw_rad", "max_tilt_rad",
                "omega_min_radps", "omega_max_radps", "wall_s", "saturation_s"):
        assert isinstance(m[key], float), key
    assert m["rms_xy_m"] < 0.02 and m["form"] == "feedforward"
    assert m["window_s"][0] == pytest.approx(2 * math.pi * 10, abs=0.01)


def test_cli_step_reports_settling_and_text_output(capsys):
    rc, out, _ = _run_cli(capsys, "--scenario", "step-4", "--json")
    assert rc == 0
    m = json.loads(out)
    assert set(m["settling_s"]) == {"x", "y", "z", "yaw"}
    assert all(0 < v < 60 for v in m["settling_s"].values())
    rc, out, _ = _run_cli(capsys, "--trajectory", "step", "--x", "1", "--y", "-1",
                          "--duration", "20", "--form", "feedforward")
    assert rc == 0
    assert "settling" in out and "overshoot" in out and "real time" in out


def test_cli_overrides_reach_the_trajectory(capsys):
    rc, out, _ = _run_cli(capsys, "--trajectory", "lemniscate", "--ax", "1.0",
                          "--az", "0.2", "--duration", "10", "--json")
    assert rc == 0
    m = json.loads(out)
    assert m["trajectory"] == "lemniscate"


def test_cli_monte_carlo(capsys):
    rc, out, err = _run_cli(capsys, "--trajectory", "figure8", "--duration", "3",
                            "--monte-carlo", "20", "--json")
    assert rc == 0
    m = json.loads(out)
    assert m["n_vehicles"] == 20 and 0.0 <= m["success_rate"] <= 1.0
    assert set(m["rms_xy_m_percentiles"]) == {"p50", "p90", "p99"}
    from spider_hil.kernels import available

    assert m["engine"] == ("numba" if available() else "numpy")
    rc, out, _ = _run_cli(capsys, "--trajectory", "figure8", "--duration", "3",
                          "--monte-carlo", "20", "--json", "--engine", "numpy")
    m2 = json.loads(out)
    assert rc == 0 and m2["engine"] == "numpy"
    for key in ("rms_xy_m_percentiles", "max_xy_m_percentiles"):  # engines agree (1e-9 m)
        for p, v in m[key].items():
            assert abs(m2[key][p] - v) < 1e-9


def test_cli_plots(capsys, tmp_path):
    rc, out, _ = _run_cli(capsys, "--trajectory", "figure8", "--duration", "5",
                          "--plot", str(tmp_path))
    assert rc == 0
    for name in ("xy.png", "axes.png", "rotors.png"):
        assert (tmp_path / name).stat().st_size > 1000


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--trajectory", "figure8", "--period", "-2"], "period_s"),
        (["--trajectory", "figure8", "--duration", "-5"], "duration"),
        (["--gains", "no/such/table.npz"], "no such file"),
        (["--gains", "sched-pi7"], "unknown gain table"),
        (["--start", "1,2,3"], "--start"),
        (["--monte-carlo", "-3"], "monte-carlo"),
    ],
)
def test_cli_bad_input_is_one_clear_line(capsys, argv, needle):
    rc, out, err = _run_cli(capsys, *argv)
    assert rc == 2
    assert needle in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_scenarios_start_away_from_the_reference():
    for name in ("helix", "lemniscate", "figure8-exact"):
        sc = SCENARIOS[name]
        d = np.linalg.norm(np.subtract(sc.start_pose[:3], sc.trajectory.start_pose()[:3]))
        assert d >= 0.9

"""The thesis's runs as named scenarios: each stays in its sane envelope; the ``sim`` verb."""

import json
import math

import numpy as np
import pytest

from spider_hil.cli import main
from spider_hil.metrics import tracking_metrics
from spider_hil.scenarios import (
    DEFAULT_TABLE,
    SCENARIOS,
    get_scenario,
    load_schedule,
    run_scenario,
)
from spider_hil.sim import initial_state, monte_carlo
from spider_hil.trajectories import make_trajectory

# The test's own bounds (the envelopes in spider_hil/scenarios.py are production code:
# loosening them must not loosen this test). Measured 2026-12-18 with
# ``run_scenario(name)``: (xy RMS m, max tilt rad, final position error m); identical to
# the printed digits under the default OpenBLAS kernel and OPENBLAS_CORETYPE=Haswell.
MEASURED = {
    "figure8-pi3": (7.0e-5, 0.1814, 1.89e-3), "figure8-pi12": (6.0e-5, 0.2019, 1.90e-3),
    "figure8-pi30": (6.0e-5, 0.2026, 1.90e-3), "figure8-1deg": (6.0e-5, 0.2028, 1.90e-3),
    "figure8-exact": (6.0e-5, 0.2028, 1.90e-3), "helix": (1.7e-4, 0.6799, 1.54e-2),
    "lemniscate": (6.0e-5, 0.1990, 2.62e-3),
    "step-1": (1.1338, 0.0969, 2.62e-2), "step-2": (0.6957, 0.1283, 3.04e-3),
    "step-3": (0.5142, 0.1364, 8.81e-5), "step-4": (0.4446, 0.4233, 3.5e-10),
}


def test_every_scenario_has_measured_bounds():
    assert set(MEASURED) == set(SCENARIOS)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_scenario_stays_in_its_envelope(name):
    sc = SCENARIOS[name]
    res = run_scenario(name)
    m = tracking_metrics(res)
    assert sc.check(m, res) == [], name
    rms_xy, tilt, final = MEASURED[name]
    err = float(np.linalg.norm(res.x_final[:3] - res.ref[-1, :3]))
    if name.startswith("step-"):
        # a step's xy RMS is how fast the published preset closes the 2.8 m offset: either
        # way off is a changed response. ±5 % of the measured figure (digits printed: 1e-4)
        assert m["rms_xy_m"] == pytest.approx(rms_xy, rel=0.05), m["rms_xy_m"]
    else:
        # tracking after the first loop is sub-mm (the feedforward form); 2x the measured
        # figure still fails a feedforward that breaks (the thesis form lags 0.7 m)
        assert m["rms_xy_m"] < 2 * rms_xy, m["rms_xy_m"]
    # tilt: + 0.05 rad (3°) over the measured peak; final error: 2x measured + 1 µm
    assert m["max_tilt_rad"] < tilt + 0.05, m["max_tilt_rad"]
    assert err < 2 * final + 1e-6, err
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
    # integrators alone lag the moving reference: measured 0.6969 m xy RMS (both OpenBLAS
    # kernels), held to ±5 %; a thesis form that tracked (or diverged) fails
    assert m["rms_xy_m"] == pytest.approx(0.697, rel=0.05), m["rms_xy_m"]
    assert m["max_tilt_rad"] < 0.1445 + 0.05  # measured 0.1445 rad, + 3°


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
    tp = m["trajectory_params"]  # the trajectory flown: the overrides and the defaults
    assert tp["kind"] == "lemniscate" and tp["ax_m"] == 1.0 and tp["az_mps"] == 0.2
    assert tp["ay_m"] == 2.0 and tp["period_s"] == 10.0  # not overridden: thesis values
    rc, out, _ = _run_cli(capsys, "--trajectory", "lemniscate", "--duration", "10", "--json")
    assert rc == 0
    d = json.loads(out)
    assert d["trajectory_params"]["ax_m"] == 2.0 and d["trajectory_params"]["az_mps"] == 0.5
    assert d["rms_xy_m"] != m["rms_xy_m"]  # and a different flight was flown


def test_cli_monte_carlo(capsys):
    rc, out, err = _run_cli(capsys, "--trajectory", "figure8", "--duration", "3",
                            "--monte-carlo", "20", "--json")
    assert rc == 0
    m = json.loads(out)
    assert m["n_vehicles"] == 20 and m["trajectory_params"]["kind"] == "figure8"
    # the success rate the criteria give for this run, recomputed from the same batch
    # (seed 0): 3 s is before the vehicles converge, so the criteria discriminate: 8 of
    # 20 final errors < 0.5 m (measured; the nearest are 0.479 and 0.517 m, far from
    # rounding), none tilted beyond 1 rad
    traj = make_trajectory("figure8")
    res = monte_carlo(load_schedule(DEFAULT_TABLE), traj, 3.0, 20, seed=0,
                      form="feedforward", x0=initial_state(traj.start_pose()))
    final = np.linalg.norm(res.x_final[:, :3] - res.ref[-1, :3], axis=1)
    ok = res.finite & (res.tilt_max_rad < 1.0) & (final < 0.5)
    assert 0 < ok.sum() < 20
    assert m["success_rate"] == ok.sum() / 20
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

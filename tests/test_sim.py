"""Offline simulator: the fast path is the model's physics, the batch equals the single runs,
the floor holds, tracking quality, Monte Carlo and the metrics."""

import math

import numpy as np
import pytest

from spider_hil import ROLLING_SPIDER, kernels
from spider_hil.controller import TrackingController
from spider_hil.metrics import first_loop_s, nearest_rank, step_response, tracking_metrics
from spider_hil.model import plant_step
from spider_hil.scenarios import load_schedule
from spider_hil.sim import (
    SimResult,
    initial_state,
    monte_carlo,
    resolve_engine,
    simulate,
    simulate_batch,
)
from spider_hil.trajectories import Figure8, Helix, Step, join


@pytest.fixture(scope="module")
def sched():
    return load_schedule("sched-pi12-vel")


NEEDS_NUMBA = pytest.mark.skipif(not kernels.available(),
                                 reason="numba not installed (the 'fast' extra; dev has it)")


@pytest.fixture(params=["numpy", pytest.param("numba", marks=NEEDS_NUMBA)])
def engine(request):
    """Both engines of the batched simulator must pass every batch test."""
    return request.param


def _reference_loop(schedule, traj, n, x0, af, substeps=1, force=None, form="feedforward"):
    """The same closed loop through the public numpy API: controller.step + plant_step."""
    c = TrackingController(schedule, form)
    x = np.asarray(x0, dtype=float)
    w = None
    ref = np.zeros(11)
    xs = []
    for k in range(n):
        traj.fill_ref(k * schedule.period_s, ref)
        u = c.step(x, ref)
        xs.append(x)
        x, w = plant_step(x, u, schedule.period_s, af, substeps, force, w)
    return np.array(xs), x


@pytest.mark.parametrize(
    ("af", "substeps", "force"),
    [
        (ROLLING_SPIDER, 1, None),
        (ROLLING_SPIDER.model_copy(update={"motor_tau_s": 0.02}), 1, None),
        (ROLLING_SPIDER.model_copy(update={"mass_kg": 0.075}), 3, np.array([0.01, -0.02, 0.005])),
    ],
    ids=["plain", "motor-lag", "heavier+force+substeps"],
)
def test_fast_path_equals_model_plant_step(sched, af, substeps, force, engine):
    traj = join((0.0, 0.0, 0.0, 0.0), Figure8(), speed_mps=1.0)  # takes off from the floor
    n = 600
    res = simulate(sched, traj, n * sched.period_s, x0=initial_state(), airframe=af,
                   substeps=substeps, force_ned_n=force, engine=engine)
    xs, x_last = _reference_loop(sched, traj, n, initial_state(), af, substeps, force)
    # same operations on floats vs. numpy: agreement to roundoff growth (1e-9 m)
    np.testing.assert_allclose(res.x, xs, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.x_final, x_last, rtol=0, atol=1e-9)
    assert res.x.shape == (n, 12) and res.u.shape == (n, 4) and res.ref.shape == (n, 11)
    assert np.min(res.x[:, 2]) < -0.5  # it did take off



@NEEDS_NUMBA
def test_single_vehicle_engines_agree():
    # compiled and interpreted RK4 do the same IEEE operations in the same order (bit for
    # bit on this machine); the test allows 1e-12 m for another compiler's choices
    sched = load_schedule("sched-1deg-vel")
    traj = join((0.0, 0.0, 0.0, 0.0), Figure8(), speed_mps=1.0)
    af = ROLLING_SPIDER.model_copy(update={"motor_tau_s": 0.02})
    runs = [simulate(sched, traj, 20.0, x0=initial_state(), airframe=af, substeps=2,
                     force_ned_n=[0.01, 0.0, -0.01], engine=e) for e in ("numpy", "numba")]
    np.testing.assert_allclose(runs[1].x, runs[0].x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(runs[1].u, runs[0].u, rtol=1e-12, atol=0)
    assert runs[0].x[0, 2] == 0.0 and runs[0].x[-1, 2] < -0.5  # took off from the floor

def test_batch_equals_single_runs(sched, engine):
    traj = Helix(duration_s=20.0)
    start = traj.start_pose()
    x0 = np.array([initial_state((start[0] + dx, start[1], start[2] + dz, start[3]))
                   for dx, dz in ((0.0, 0.0), (0.5, 0.3), (-0.4, -0.2))])
    afs = [ROLLING_SPIDER, ROLLING_SPIDER.model_copy(update={"mass_kg": 0.072}),
           ROLLING_SPIDER.model_copy(update={"ixx_kgm2": 0.075e-3, "ct": 0.0105})]
    force = np.array([[0, 0, 0], [0.01, 0, 0], [0, -0.01, 0.01]])
    for form in ("feedforward", "thesis"):
        b = simulate_batch(sched, traj, 4.0, x0=x0, airframes=afs, force_ned_n=force,
                           form=form, store=True, engine=engine)
        for j in range(3):
            s = simulate(sched, traj, 4.0, x0=x0[j], airframe=afs[j], force_ned_n=force[j],
                         form=form)
            # vectorised vs scalar arithmetic, 800 steps: 1e-8 m
            np.testing.assert_allclose(b.x[:, j], s.x, rtol=0, atol=1e-8)
            np.testing.assert_allclose(b.x_final[j], s.x_final, rtol=0, atol=1e-8)
            m = tracking_metrics(s)
            assert b.tilt_max_rad[j] == pytest.approx(m["max_tilt_rad"], abs=1e-9)
            assert b.omega_max_radps[j] == pytest.approx(m["omega_max_radps"], rel=1e-9)
    assert b.n_vehicles == 3 and b.finite.all() and b.engine == engine


def test_batch_metrics_equal_single_run_metrics_on_one_airframe(sched, engine):
    # one shared airframe takes the batch's fast path (the controller's own clip gives the
    # rotor extremes); every per-step metric must still be the single run's
    traj = Figure8()
    start = traj.start_pose()
    x0 = np.array([initial_state(start),
                   initial_state((start[0] + 0.3, start[1] - 0.2, start[2], start[3] + 0.2))])
    b = simulate_batch(sched, traj, 3.0, x0=x0, store=True, engine=engine)
    for j in range(2):
        s = simulate(sched, traj, 3.0, x0=x0[j])
        np.testing.assert_allclose(b.x[:, j], s.x, rtol=0, atol=1e-8)
        np.testing.assert_allclose(b.u[:, j], s.u, rtol=1e-9, atol=1e-3)  # ω² ~ 3.5e6
        err = np.hypot(s.x[:, 0] - s.ref[:, 0], s.x[:, 1] - s.ref[:, 1])
        np.testing.assert_allclose(b.err_xy_m[:, j], err, rtol=0, atol=1e-8)
        np.testing.assert_allclose(b.err_z_m[:, j], s.x[:, 2] - s.ref[:, 2], rtol=0, atol=1e-8)
        w = np.sqrt(s.u)
        assert b.omega_min_radps[j] == pytest.approx(w.min(), rel=1e-9)
        assert b.omega_max_radps[j] == pytest.approx(w.max(), rel=1e-9)
        tilt = np.arccos(np.cos(s.x[:, 3]) * np.cos(s.x[:, 4])).max()
        assert b.tilt_max_rad[j] == pytest.approx(tilt, abs=1e-9)
    assert b.saturation_s[0] == 0.0 and b.finite.all()


def test_batch_ground_contact_equals_single_runs(sched, engine):
    # take-off from the floor, a vehicle held on it (target below the floor) and one
    # dropped from 1 m with idle motors: the batch's floor is the model's
    cases = [(Step(x_m=0.0, y_m=0.0, z_m=-1.0, yaw_rad=0.0), initial_state()),
             (Step(x_m=0.0, y_m=0.0, z_m=1.0, yaw_rad=0.0), initial_state()),
             (Step(z_m=5.0), initial_state((0, 0, -1.0, 0)))]
    for traj, x0 in cases:
        b = simulate_batch(sched, traj, 2.0, x0=np.array([x0, x0]), store=True, engine=engine)
        s = simulate(sched, traj, 2.0, x0=x0)
        assert np.max(b.x[:, :, 2]) <= 0.0
        for j in range(2):
            np.testing.assert_allclose(b.x[:, j], s.x, rtol=0, atol=1e-8)
    assert b.x_final[0, 2] == 0.0 and np.all(b.x_final[0, 6:] == 0.0)


def test_batch_saturation_metrics_equal_single_run(sched, engine):
    # recovering from a 10 rad/s tumble saturates rotors at both limits: the batch's fast
    # path must report the single run's rotor range and saturation time
    traj = Step(x_m=0.0, y_m=0.0, z_m=-2.0, yaw_rad=0.0)
    x0 = initial_state((0, 0, -2.0, 0))
    x0[3], x0[9], x0[11] = 0.3, 10.0, -10.0  # roll (rad), p, r (rad/s)
    s = simulate(sched, traj, 3.0, x0=x0, form="thesis")
    m = tracking_metrics(s)
    assert m["saturation_s"] > 0.05  # the case does saturate
    b = simulate_batch(sched, traj, 3.0, x0=np.array([x0, x0]), form="thesis", engine=engine)
    for j in range(2):
        assert b.saturation_s[j] == pytest.approx(m["saturation_s"], abs=1e-9)
        assert b.omega_min_radps[j] == pytest.approx(m["omega_min_radps"], abs=1e-6)
        assert b.omega_max_radps[j] == pytest.approx(m["omega_max_radps"], rel=1e-9)


def test_batch_with_equivariant_and_reference_scheduling(engine):
    ex = load_schedule("exact-vel")
    traj = Figure8()
    b = simulate_batch(ex, traj, 3.0, n_vehicles=2, scheduling="reference_yaw", store=True,
                       engine=engine)
    s = simulate(ex, traj, 3.0, scheduling="reference_yaw")
    np.testing.assert_allclose(b.x[:, 1], s.x, rtol=0, atol=1e-8)



def test_batch_with_mixed_motor_lags_equals_single_runs(sched, engine):
    # a vehicle without a motor lag flies its command even when others have one (the lag
    # path used to blend its rotor speeds too), with two RK4 sub-steps and a force
    traj = Figure8()
    x0 = initial_state(traj.start_pose())
    afs = [ROLLING_SPIDER.model_copy(update={"motor_tau_s": 0.03}), ROLLING_SPIDER,
           ROLLING_SPIDER.model_copy(update={"motor_tau_s": 0.01, "mass_kg": 0.07})]
    force = np.array([0.0, 0.01, -0.005])
    b = simulate_batch(sched, traj, 3.0, x0=np.array([x0] * 3), airframes=afs,
                       force_ned_n=force, substeps=2, store=True, engine=engine)
    for j, af in enumerate(afs):
        s = simulate(sched, traj, 3.0, x0=x0, airframe=af, force_ned_n=force, substeps=2)
        np.testing.assert_allclose(b.x[:, j], s.x, rtol=0, atol=1e-8)
        np.testing.assert_allclose(b.u[:, j], s.u, rtol=1e-9, atol=1e-3)


@NEEDS_NUMBA
@pytest.mark.parametrize("form", ["feedforward", "thesis"])
@pytest.mark.parametrize("table", ["sched-pi12-vel", "exact-vel"])
def test_numba_engine_equals_numpy_engine(table, form):
    # every output of a Monte Carlo batch (airframes, offsets, forces, motor lag, a vehicle
    # taking off from the floor), the two engines to rounding: 1e-9 m / rad, ω² rel 1e-12
    sched = load_schedule(table)
    traj = join((0.0, 0.0, -1.0, 0.0), Figure8(), speed_mps=1.0)
    kw = {"seed": 4, "form": form}
    lagged = sched.airframe.model_copy(update={"motor_tau_s": 0.02})
    runs = {}
    for eng in ("numpy", "numba"):
        mc = monte_carlo(sched, traj, 4.0, 12, engine=eng, **kw)
        x0 = np.array([initial_state(), initial_state((0.2, 0.1, -1.0, 0.3))])
        bl = simulate_batch(sched, traj, 4.0, x0=x0, airframes=[lagged, lagged],
                            store=True, form=form, engine=eng)
        runs[eng] = (mc, bl)
    for a, b in zip(runs["numpy"], runs["numba"], strict=True):
        np.testing.assert_allclose(b.x_final, a.x_final, rtol=0, atol=1e-9)
        np.testing.assert_allclose(b.err_xy_m, a.err_xy_m, rtol=0, atol=1e-9)
        np.testing.assert_allclose(b.err_z_m, a.err_z_m, rtol=0, atol=1e-9)
        np.testing.assert_allclose(b.tilt_max_rad, a.tilt_max_rad, rtol=0, atol=1e-9)
        np.testing.assert_allclose(b.omega_min_radps, a.omega_min_radps, rtol=1e-12)
        np.testing.assert_allclose(b.omega_max_radps, a.omega_max_radps, rtol=1e-12)
        np.testing.assert_array_equal(b.saturation_s, a.saturation_s)
        np.testing.assert_array_equal(b.finite, a.finite)
        np.testing.assert_array_equal(b.ref, a.ref)
    a, b = runs["numpy"][1], runs["numba"][1]
    np.testing.assert_allclose(b.x, a.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.u, a.u, rtol=1e-12, atol=1e-6)
    assert a.x[0, 0, 2] == 0.0 and a.x[-1, 0, 2] < -0.5  # vehicle 0 took off from the floor



@NEEDS_NUMBA
@pytest.mark.parametrize("kernel", ["batch", "scalar"])
def test_numba_kernel_is_checked_against_the_interpreted_physics(monkeypatch, kernel):
    # numba's cache tracks kernels.py only: warm_up flies one period (with an external
    # force) against the interpreted dynamics_scalar and recompiles on a mismatch; physics
    # the kernel cannot reproduce even after recompiling is refused
    assert kernels._matches_interpreted_physics(kernel)
    from spider_hil import model

    real = model.dynamics_scalar

    def edited(x, u, c, fx=0.0, fy=0.0, fz=0.0):  # only the force law changed
        d = list(real(x, u, c, fx, fy, fz))
        d[6] += fx / c.m
        return tuple(d)

    monkeypatch.setattr(model, "dynamics_scalar", edited)  # what the interpreted RK4 flies
    monkeypatch.setattr(kernels, "_checked", set())
    assert not kernels._matches_interpreted_physics(kernel)
    with pytest.raises(RuntimeError, match="disagrees with spider_hil.model.dynamics_scalar"):
        kernels.warm_up(kernel)


@NEEDS_NUMBA
def test_auto_falls_back_to_numpy_when_a_kernel_fails(sched, monkeypatch):
    def broken(kernel="batch"):
        raise RuntimeError("no LLVM today")

    monkeypatch.setattr(kernels, "warm_up", broken)
    with pytest.warns(RuntimeWarning, match="no LLVM today"):
        b = simulate_batch(sched, Figure8(), 0.1, n_vehicles=2)
    with pytest.warns(RuntimeWarning, match="using the numpy engine"):
        s = simulate(sched, Figure8(), 0.1)
    assert b.finite.all() and np.isfinite(s.x_final).all()
    assert b.engine == "numpy" and s.engine == "numpy"
    with pytest.raises(RuntimeError, match="no LLVM today"):
        simulate_batch(sched, Figure8(), 0.1, n_vehicles=2, engine="numba")


@NEEDS_NUMBA
def test_batch_kernel_compiles_once_for_every_kind_of_run(sched):
    # read-only (broadcast) arguments would be typed apart by numba and compile a second
    # kernel inside the timed loop: every kind of run shares the warm-up's signature
    kernels.warm_up("batch")
    lag = ROLLING_SPIDER.model_copy(update={"motor_tau_s": 0.02})
    simulate_batch(sched, Figure8(), 0.05, n_vehicles=1, airframes=[lag],
                   force_ned_n=[0.0, 0.01, 0.0], engine="numba")
    monte_carlo(sched, Figure8(), 0.05, 3, engine="numba")
    simulate_batch(load_schedule("exact-vel"), Figure8(), 0.05, n_vehicles=2, form="thesis",
                   engine="numba")
    assert len(kernels.batch_step.signatures) == 1


def test_engine_choice_is_validated(sched, monkeypatch):
    with pytest.raises(ValueError, match="engine must be one of auto, numba, numpy"):
        simulate_batch(sched, Figure8(), 0.1, n_vehicles=2, engine="cuda")
    assert resolve_engine("numpy") == "numpy"
    monkeypatch.setattr(kernels, "numba", None)  # as on a machine without the extra
    assert resolve_engine("auto") == "numpy"
    with pytest.raises(ValueError, match=r"pip install 'spider-hil\[fast\]'"):
        resolve_engine("numba")
    b = simulate_batch(sched, Figure8(), 0.1, n_vehicles=2)  # auto falls back and flies
    assert b.finite.all() and b.engine == "numpy"


def test_a_lost_vehicle_does_not_stop_the_batch(sched, engine):
    # one vehicle pitched to 90° and spinning at 1000 rad/s goes NaN within steps: the
    # batch flies on, reports it not finite, and its neighbour flies as alone (the table
    # lookup of a NaN yaw used to raise IndexError, or in the kernel read out of bounds)
    traj = Figure8()
    x0 = np.array([initial_state(traj.start_pose())] * 2)
    x0[1, 4], x0[1, 9:12] = 1.5707963, 1e3
    with np.errstate(over="ignore", invalid="ignore"):  # numpy says what went NaN
        b = simulate_batch(sched, traj, 2.0, x0=x0, engine=engine)
    assert b.finite.tolist() == [True, False]
    # its metrics say so (NaN) on both engines, its neighbour's do not
    for m in (b.tilt_max_rad, b.omega_min_radps, b.omega_max_radps):
        assert np.isfinite(m[0]) and np.isnan(m[1])
    s = simulate(sched, traj, 2.0, x0=x0[0])
    np.testing.assert_allclose(b.x_final[0], s.x_final, rtol=0, atol=1e-8)

def test_the_floor_holds_and_nothing_winds_up(sched):
    # a target below the floor: the vehicle stays landed, never below z = 0
    res = simulate(sched, Step(x_m=0.0, y_m=0.0, z_m=1.0, yaw_rad=0.0), 2.0, x0=initial_state())
    assert np.max(res.x[:, 2]) <= 0.0
    np.testing.assert_allclose(res.x[:, 3:], 0.0, atol=0)
    # dropped from 1 m with the motors idle: lands, stays at z = 0, at rest
    r2 = simulate(sched, Step(z_m=5.0), 2.0, x0=initial_state((0, 0, -1.0, 0)))
    assert np.max(r2.x[:, 2]) <= 0.0
    assert r2.x_final[2] == 0.0 and np.all(r2.x_final[6:] == 0.0)


def test_feedforward_tracks_the_figure8_within_2cm():
    ex = load_schedule("exact-vel")
    f8 = Figure8()
    res = simulate(ex, f8, 140.0, form="feedforward")
    m = tracking_metrics(res)
    assert m["window_s"][0] == pytest.approx(first_loop_s(f8), abs=0.01)
    assert m["rms_xy_m"] < 0.02  # the quality goal
    # what is flown: measured 5.91e-5 m (numpy and numba engines, default and Haswell
    # OpenBLAS kernels, identical digits); 2x still fails a feedforward that partly breaks
    assert m["rms_xy_m"] < 1.2e-4
    assert m["max_tilt_rad"] < 0.3 and m["saturation_s"] == 0.0
    assert m["omega_min_radps"] > 1700 and m["omega_max_radps"] < 2200


def test_thesis_form_lags_but_stays_bounded():
    grid = load_schedule("sched-pi3-vel")
    res = simulate(grid, Figure8(), 70.0, form="thesis")
    m = tracking_metrics(res)
    # integrators alone lag the moving reference: measured 0.7183 m xy RMS in the window
    # after the first loop (both engines and OpenBLAS kernels), held to ±5 %; a thesis
    # form that tracked like the feedforward (6e-5 m) or diverged fails
    assert m["rms_xy_m"] == pytest.approx(0.718, rel=0.05), m["rms_xy_m"]
    assert m["max_tilt_rad"] < 0.0206 + 0.05  # measured 0.0206 rad, + 3°


def test_monte_carlo_small_batch(sched):
    # ±10 % mass, ±5 % thrust coefficient: the z integrator needs ~10 s to take it up
    b = monte_carlo(sched, Figure8(), 12.0, 16, seed=3, offset_m=0.2)
    assert b.finite.all()
    assert np.all(b.tilt_max_rad < 0.6)
    final = np.linalg.norm(b.x_final[:, :3] - b.ref[-1, :3], axis=1)
    assert np.all(final < 0.1)
    assert np.ptp(b.x_final[:, 0]) > 0  # the vehicles really differ
    b2 = monte_carlo(sched, Figure8(), 12.0, 16, seed=3, offset_m=0.2)
    np.testing.assert_array_equal(b.x_final, b2.x_final)  # seeded


def test_bad_inputs_are_refused(sched):
    with pytest.raises(ValueError, match="duration_s"):
        simulate(sched, Figure8(), -1.0)
    with pytest.raises(ValueError, match="duration_s"):
        simulate(sched, Figure8(), float("nan"))
    with pytest.raises(ValueError, match="x0"):
        simulate(sched, Figure8(), 1.0, x0=[float("nan")] * 12)
    with pytest.raises(ValueError, match="substeps"):
        simulate(sched, Figure8(), 1.0, substeps=0)
    with pytest.raises(ValueError, match="inconsistent"):
        simulate_batch(sched, Figure8(), 1.0, n_vehicles=3, x0=np.zeros((2, 12)))


def test_step_metrics_on_a_known_response():
    t = np.arange(0, 20, 0.005)
    y = 1.0 - np.exp(-t / 2.0)  # first order, τ = 2 s: 2 % band reached at τ ln 50
    settle, over = step_response(t, y, 1.0, band_rel=0.02, band_abs=0.0)
    assert settle == pytest.approx(2.0 * math.log(50), abs=0.01)
    assert over == 0.0
    y2 = 1.0 - np.exp(-t) * np.cos(2 * t)  # underdamped: peak where tan 2t = −1/2
    _, over2 = step_response(t, y2, 1.0)
    tp = (math.pi - math.atan(0.5)) / 2
    # sampled at 5 ms: the peak is flat to 1e-5 relative there
    assert over2 == pytest.approx(100 * math.exp(-tp) * 2 / math.sqrt(5), rel=1e-4)
    assert step_response(t, y, 2.0)[0] is None  # never settles at 2


def test_tracking_metrics_of_a_synthetic_result():
    n = 1000
    t = np.arange(n) * 0.005
    ref = np.zeros((n, 11))
    ref[:, 2] = -2.0
    x = np.zeros((n, 12))
    x[:, 0] = 0.03  # constant 3 cm x error
    x[:, 2] = -2.0
    x[:, 5] = 2 * np.pi + 0.01  # yaw a turn away: 0.01 rad error
    u = np.full((n, 4), ROLLING_SPIDER.hover_omega_sq)
    u[:100, 0] = ROLLING_SPIDER.omega_sq_max
    m = tracking_metrics(SimResult(t, x, u, ref, airframe=ROLLING_SPIDER), step=True)
    assert m["rms_xy_m"] == pytest.approx(0.03) and m["max_xy_m"] == pytest.approx(0.03)
    assert m["rms_yaw_rad"] == pytest.approx(0.01, abs=1e-9)
    assert m["saturation_s"] == pytest.approx(0.5)
    assert m["omega_max_radps"] == pytest.approx(ROLLING_SPIDER.omega_max_radps)
    assert set(m["settling_s"]) == {"x", "y", "z", "yaw"}
    with pytest.raises(ValueError, match="needs"):
        tracking_metrics(SimResult(t, x[:, :6], u, ref))


def test_measurement_noise_is_seeded(sched):
    std = [0.01] * 3 + [0.002] * 3 + [0.02] * 3 + [0.01] * 3
    a = simulate(sched, Figure8(), 3.0, meas_noise_std=std, seed=5)
    b = simulate(sched, Figure8(), 3.0, meas_noise_std=std, seed=5)
    c = simulate(sched, Figure8(), 3.0)
    np.testing.assert_array_equal(a.x, b.x)
    assert np.max(np.abs(a.x[:, :3] - c.x[:, :3])) > 1e-4  # the noise reached the loop
    m = tracking_metrics(a)
    assert m["finite"] and m["max_xy_m"] < 0.5  # noisy but flying


def test_nearest_rank_is_the_textbook_percentile():
    """The nearest-rank rule against numpy's ``inverted_cdf`` (the same definition, written
    differently): exact, on random sizes including the 20 the RTT gate relies on."""
    rng = np.random.default_rng(3)
    for n in (1, 2, 19, 20, 21, 50, 101):
        v = rng.exponential(5.0, n)
        for q in (0.5, 0.95, 0.99, 1.0):
            assert nearest_rank(v, q) == np.percentile(v, 100 * q, method="inverted_cdf")
    assert nearest_rank([1.0] * 19 + [200.0], 0.95) == 1.0   # one outlier in 20: not p95
    assert nearest_rank([1.0] * 18 + [200.0] * 2, 0.95) == 200.0
    assert nearest_rank([], 0.95) is None

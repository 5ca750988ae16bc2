"""The gain-scheduled tracking controller: law, interpolation with wrap-around, yaw handling,
saturation and anti-windup, both reference forms, and the equivariant schedule."""

import math

import numpy as np
import pytest

from spider_hil import ROLLING_SPIDER
from spider_hil.controller import YAW_ACC_FF_MAX, TrackingController, schedule_gains_at
from spider_hil.conventions import SAMPLE_TIME_S, State
from spider_hil.design import design_tracking
from spider_hil.model import dynamics
from spider_hil.presets import get_preset
from spider_hil.scenarios import fixed_schedule, load_schedule
from spider_hil.sim import design_schedule


@pytest.fixture(scope="module")
def grid():
    return load_schedule("sched-pi3-vel")  # Δ = π/3, 6 points


@pytest.fixture(scope="module")
def exact():
    return load_schedule("exact-vel")


def _law(schedule, x, ref, xa, s, form):
    """Reference implementation of the control law with numpy (no saturation)."""
    k1, k2 = schedule_gains_at(schedule, s)
    xb = np.zeros(12)
    if form == "thesis":
        if schedule.kind == "grid":
            n = schedule.n_points
            f = (s % (2 * np.pi)) / schedule.spacing_rad
            i = min(int(f), n - 1)
            c = f - i
            xb[:3] = (1 - c) * schedule.x_bar[i, :3] + c * schedule.x_bar[(i + 1) % n, :3]
        else:
            xb[:3] = schedule.x_bar[0, :3]
        ub = schedule.u_bar[0]
    else:
        xb[:3], xb[6:9], xb[11] = ref[:3], ref[4:7], ref[7]
        ub = schedule.u_bar[0]  # tests below use zero reference acceleration
    xb[State.YAW] = ref[3]
    dx = x - xb
    dx[State.YAW] = (dx[State.YAW] + np.pi) % (2 * np.pi) - np.pi
    return ub - k1 @ dx + k2 @ xa


def test_hover_at_the_reference_gives_hover_input(grid):
    for form in ("thesis", "feedforward"):
        c = TrackingController(grid, form)
        x = np.zeros(12)
        x[2] = -2.0
        x[State.YAW] = 2.0
        ref = np.zeros(11)
        ref[2], ref[3] = -2.0, 2.0
        u = c.step(x, ref)
        # K·0 = 0: exactly ū up to roundoff of ū − 0 (1e-6 of 3.5e6 rad²/s²)
        np.testing.assert_allclose(u, grid.u_bar, rtol=0, atol=1e-6)
        np.testing.assert_allclose(c.xa, 0.0, atol=0)
        assert not c.saturated


@pytest.mark.parametrize("form", ["thesis", "feedforward"])
@pytest.mark.parametrize("sched_name", ["sched-pi3-vel", "exact-vel"])
def test_law_equals_reference_implementation(form, sched_name):
    sched = load_schedule(sched_name)
    rng = np.random.default_rng(1)
    c = TrackingController(sched, form, "measured_yaw")
    for _ in range(50):
        x = rng.normal(0, 0.05, 12)
        x[:3] += (0.1, -0.2, -2.0)
        # yaw far outside [0, 2π): several turns either way, and values near the wrap
        x[State.YAW] = rng.choice([rng.uniform(-20, 20), 2 * np.pi - 1e-12, -1e-12, 0.0])
        ref = np.zeros(11)
        ref[:4] = (0.2, -0.1, -2.05, x[State.YAW] + rng.uniform(-0.3, 0.3))
        ref[4:8] = rng.normal(0, 0.1, 4)
        xa = rng.normal(0, 1e-3, 4)
        c.reset()  # no previous reference: no yaw-acceleration term (tested below)
        c.xa = xa
        u = c.step(x, ref).copy()
        want = _law(sched, x, ref, xa, x[State.YAW], form)
        # same arithmetic in another order: 1e-9 relative of ω² ~ 3.5e6
        np.testing.assert_allclose(u, want, rtol=1e-9, atol=1e-3)


def test_law_equals_python_control_gain_scheduled_state_feedback(grid):
    # an oracle outside this repository: python-control's gain-scheduled state feedback
    # (create_statefbk_iosystem, gains interpolated linearly over the yaw grid, scheduled
    # on the measured yaw) on the plant augmented with the integrators ξ̇ = C x, so that
    # u = ū − K ([x, ξ] − [x̄, ξ_d]) is the thesis law with xa = −(ξ − ξ_d). Inside the
    # grid's span (python-control does not wrap around) and with small yaw errors (nor does
    # it take the shortest angle)
    import control as ct

    from spider_hil.design import augmented_model

    k = [np.hstack([grid.K1[i], grid.K2[i]]) for i in range(grid.n_points)]
    a, b = augmented_model(0.0)
    plant = ct.ss(a, b, np.eye(16), np.zeros((16, 4)))
    pc, _ = ct.create_statefbk_iosystem(plant, (k, list(grid.psi_grid_rad)),
                                        gainsched_indices=[16 + 4 + State.YAW])
    c = TrackingController(grid, "thesis", "measured_yaw")
    rng = np.random.default_rng(5)
    for _ in range(30):
        x = rng.normal(0, 0.05, 12)
        x[:3] += (0.1, -0.2, -2.0)
        x[State.YAW] = rng.uniform(0.0, grid.psi_grid_rad[-1])
        ref = np.zeros(11)
        ref[:4] = (0.2, -0.1, -2.05, x[State.YAW] + rng.uniform(-0.3, 0.3))
        xa = rng.normal(0, 1e-3, 4)
        c.reset()
        c.xa = xa
        u = c.step(x, ref).copy()
        f = x[State.YAW] / grid.spacing_rad
        i = int(f)
        xd = np.zeros(16)  # x̄ as designed (interpolated like the gains), ψ̄ = ψ_ref
        xd[:3] = (1 - (f - i)) * grid.x_bar[i, :3] + (f - i) * grid.x_bar[i + 1, :3]
        xd[State.YAW] = ref[3]
        want = pc.output(0.0, np.zeros(0), np.concatenate([xd, grid.u_bar, x, -xa]))
        np.testing.assert_allclose(u, want, rtol=1e-9, atol=1e-3)  # ω² ~ 3.5e6


def test_interpolation_wraps_and_is_continuous(grid):
    k_lo = schedule_gains_at(grid, 2 * np.pi - 1e-9)[0]
    k_hi = schedule_gains_at(grid, 0.0)[0]
    # continuity across the wrap: one grid step of gain change times 1e-9/Δ
    np.testing.assert_allclose(k_lo, k_hi, rtol=0, atol=1e-6 * np.max(np.abs(k_hi)))
    np.testing.assert_allclose(schedule_gains_at(grid, 4 * np.pi + 1.0)[0],
                               schedule_gains_at(grid, 1.0)[0], rtol=1e-12, atol=0)
    np.testing.assert_allclose(schedule_gains_at(grid, -1.0)[0],
                               schedule_gains_at(grid, 2 * np.pi - 1.0)[0], rtol=1e-12, atol=0)
    # at a grid point the table's own design, midway the average of the neighbours
    np.testing.assert_allclose(schedule_gains_at(grid, np.pi / 3)[0], grid.K1[1], rtol=1e-12)
    mid = schedule_gains_at(grid, 11 * np.pi / 6)[0]
    np.testing.assert_allclose(mid, 0.5 * (grid.K1[5] + grid.K1[0]), rtol=1e-12, atol=1e-12)


def test_agrees_with_gaintable_interpolation(grid, exact):
    from spider_hil import gaintable as gt

    for sched in (grid, exact):
        for s in (-7.0, 0.3, 3.0, 6.2, 13.0):
            k1, k2 = gt.interpolate_gains(sched, s)[:2]
            m1, m2 = schedule_gains_at(sched, s)
            np.testing.assert_allclose(m1, k1, rtol=1e-12, atol=1e-9)
            np.testing.assert_allclose(m2, k2, rtol=1e-12, atol=1e-9)


def test_equivariant_schedule_equals_direct_designs(exact):
    # docs/design.md §3: equal x/y weights ⇒ K(ψ) = K(0) T(ψ)⁻¹ exactly. Tolerance 1e-8 of the
    # largest gain, as test_gaintable holds the same property: both designs are solved to
    # roundoff (measured: ≤ 5.6e-14 relative under the default, Haswell and Prescott
    # OpenBLAS kernels), so 1e-8 leaves 5 orders of margin and still fails any real error
    p = get_preset("schedule-penalties")
    for psi in (0.7, 2.5, 4.0, 5.9):
        d = design_tracking(psi, p.Q, p.R, ROLLING_SPIDER, SAMPLE_TIME_S, (0.0, 0.0, -2.0))
        k1, k2 = schedule_gains_at(exact, psi)
        scale = np.max(np.abs(d.K1))
        np.testing.assert_allclose(k1, d.K1, rtol=0, atol=1e-8 * scale)
        np.testing.assert_allclose(k2, d.K2, rtol=0, atol=1e-8 * np.max(np.abs(d.K2)))


def test_yaw_error_is_the_shortest_angle_and_the_integrator_continuous(exact):
    c = TrackingController(exact, "thesis")
    x = np.zeros(12)
    x[2] = -2.0
    x[State.YAW] = math.pi - 0.01
    ref = np.array([0, 0, -2.0, -math.pi + 0.01] + [0.0] * 7)
    u_a = c.step(x, ref).copy()
    assert c.xa[3] == pytest.approx(SAMPLE_TIME_S * 0.02, rel=1e-9)
    # the same geometry expressed 5 turns later gives the same command
    c2 = TrackingController(exact, "thesis")
    x2 = x.copy()
    x2[State.YAW] += 10 * math.pi
    ref2 = ref.copy()
    ref2[3] -= 4 * math.pi
    np.testing.assert_allclose(c2.step(x2, ref2), u_a, rtol=1e-9)
    assert c2.xa[3] == pytest.approx(c.xa[3], rel=1e-6)


def test_saturation_clips_and_holds_the_integrator(grid):
    c = TrackingController(grid, "feedforward")
    x = np.zeros(12)
    ref = np.zeros(11)
    ref[2] = -200.0  # 200 m climb error: full throttle
    c.xa = [0.1, 0.2, 0.3, 0.4]
    u = c.step(x, ref)
    assert c.saturated
    assert np.all(u >= 0.0) and np.all(u <= ROLLING_SPIDER.omega_sq_max)
    assert np.max(u) == pytest.approx(ROLLING_SPIDER.omega_sq_max)
    np.testing.assert_allclose(c.xa, [0.1, 0.2, 0.3, 0.4])  # anti-windup: held
    ref[2] = 0.0
    x[2] = 0.0
    c.step(x, ref)
    assert not c.saturated


def test_freeze_integrator_and_reset(grid):
    c = TrackingController(grid, "thesis")
    x = np.zeros(12)
    ref = np.array([0.01, 0.0, -0.01, 0.0] + [0.0] * 7)
    c.freeze_integrator = True
    c.step(x, ref)
    np.testing.assert_allclose(c.xa, 0.0)
    c.freeze_integrator = False
    c.step(x, ref)
    assert c.xa[0] == pytest.approx(SAMPLE_TIME_S * 0.01)
    c.reset()
    np.testing.assert_allclose(c.xa, 0.0)
    with pytest.raises(ValueError, match="4 finite"):
        c.xa = [1.0, float("nan"), 0.0, 0.0]


def test_step_returns_an_internal_buffer(grid):
    c = TrackingController(grid)
    x = np.zeros(12)
    ref = np.zeros(11)
    a = c.step(x, ref)
    b = c.step(x, ref)
    assert a is b and a.shape == (4,)


def test_bad_options_are_refused(grid):
    with pytest.raises(ValueError, match="form"):
        TrackingController(grid, "magic")
    with pytest.raises(ValueError, match="scheduling"):
        TrackingController(grid, "thesis", "altitude")
    assert TrackingController(grid).scheduling == grid.scheduling


def test_feedforward_holds_a_steady_turn_exactly(exact):
    """With the reference acceleration fed forward, the state on a steady level turn is an
    equilibrium of the closed loop: ẋ from the command equals the reference's derivative."""
    c = TrackingController(exact, "feedforward")
    v, radius = 2.0, 5.0  # m/s, m: centripetal 0.8 m/s² toward −y at this instant
    ref = np.array([1.0, 2.0, -2.0, 0.0, v, 0.0, 0.0, 0.0, 0.0, v * v / radius, 0.0])
    bank = math.atan2(v * v / radius, 9.81)
    x = np.zeros(12)
    x[:3], x[6] = ref[:3], v
    x[State.ROLL] = bank
    c.reset()
    u = c.step(x, ref).copy()
    xdot = dynamics(x, u)
    # translational acceleration = the reference's (1e-9 m/s² of roundoff)
    np.testing.assert_allclose(xdot[6:9], ref[8:11], atol=1e-9)
    np.testing.assert_allclose(xdot[9:12], 0.0, atol=1e-9)


def test_fixed_schedule_and_in_memory_designs_agree():
    fx = fixed_schedule("step-4")
    p = get_preset("step-4")
    d = design_tracking(p.yaw_rad, p.Q, p.R)
    for s in (0.0, 1.0, 5.0):
        np.testing.assert_allclose(schedule_gains_at(fx, s)[0], d.K1, rtol=1e-12)
    small = design_schedule("schedule-penalties", n_points=6)
    np.testing.assert_allclose(small.K1, load_schedule("sched-pi3-vel").K1, rtol=1e-6,
                               atol=1e-6 * np.max(np.abs(small.K1)))


def test_yaw_acceleration_feedforward(exact):
    """Feedforward form: Izz ψ̈/(4 km) on rotors 1, 3 (−) on 2, 4, ψ̈ from successive refs."""
    af = exact.airframe
    x = np.zeros(12)
    x[2] = -2.0
    ref = np.zeros(11)
    ref[2] = -2.0
    for acc, want in ((0.5, 0.5), (-2.0, -2.0), (40.0, YAW_ACC_FF_MAX)):
        c = TrackingController(exact, "feedforward")
        base = c.step(x, ref).copy()  # first step: no history
        c2 = TrackingController(exact, "feedforward")
        c2.step(x, ref)
        c2.reset()
        r1 = ref.copy()
        c2.step(x, ref)
        r1[7] = acc * exact.period_s  # ψ̇ grows by ψ̈ T in one period
        u = c2.step(x, r1).copy()
        c3 = TrackingController(exact, "feedforward")
        c3.step(x, r1)
        c3.reset()
        plain = c3.step(x, r1).copy()  # same reference without history
        dz = af.izz_kgm2 * want / (4 * af.km)
        # exactly the torque pattern on top of the plain law (roundoff of ω² ~ 1e-6)
        np.testing.assert_allclose(u - plain, [dz, -dz, dz, -dz], rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(base, exact.u_bar, atol=1e-6)
    # the thesis form has no feedforward at all
    t = TrackingController(exact, "thesis")
    t.step(x, ref)
    r1 = ref.copy()
    r1[7] = 0.01
    u_t = t.step(x, r1).copy()
    t.reset()
    np.testing.assert_allclose(u_t, t.step(x, r1), rtol=1e-12)

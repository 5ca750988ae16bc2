"""Model (docs/model.md §1–§4): equilibrium, Jacobians, controllability, conventions."""

import math

import numpy as np
import pytest

from spider_hil import ROLLING_SPIDER, Airframe
from spider_hil.conventions import (
    euler_to_q_wxyz,
    q_wxyz_to_euler,
    rotation_ned_frd,
    wrap_to_2pi,
    wrap_to_pi,
)
from spider_hil.model import (
    PlantConstants,
    dynamics,
    dynamics_scalar,
    ground_contact,
    ground_contact_scalar,
    hover_equilibrium,
    jacobians,
    plant_step,
    rk4_scalar,
    rk4_step,
)

YAWS = np.linspace(-math.pi, 2 * math.pi, 37)


def test_hover_rotor_speed():
    # docs/model.md §2: ω ≈ 1879.7 rad/s; tolerance 0.05 rad/s (the printed precision).
    assert ROLLING_SPIDER.hover_omega_radps == pytest.approx(1879.7, abs=0.05)
    assert ROLLING_SPIDER.ka == pytest.approx(4.72e-8, rel=1e-3)
    assert ROLLING_SPIDER.omega_max_radps == pytest.approx(2631, abs=0.5)


@pytest.mark.parametrize("yaw", YAWS)
def test_equilibrium_is_equilibrium(yaw):
    x_eq, u_eq = hover_equilibrium(yaw, (1.0, -2.0, -3.0))
    # Exact arithmetic cancels except for roundoff of g − ka·Σu/m: 1e-12 m/s².
    assert np.max(np.abs(dynamics(x_eq, u_eq))) < 1e-12


@pytest.mark.parametrize("yaw", YAWS)
def test_jacobians_match_central_differences(yaw):
    x_eq, u_eq = hover_equilibrium(yaw, (2.0, 2.0, -2.0))
    a, b = jacobians(yaw)
    hx = 1e-6
    a_fd = np.empty_like(a)
    for i in range(12):
        d = np.zeros(12)
        d[i] = hx
        a_fd[:, i] = (dynamics(x_eq + d, u_eq) - dynamics(x_eq - d, u_eq)) / (2 * hx)
    hu = 1e-2 * u_eq[0] * 1e-3  # 0.001 % of hover ω²
    b_fd = np.empty_like(b)
    for j in range(4):
        d = np.zeros(4)
        d[j] = hu
        b_fd[:, j] = (dynamics(x_eq, u_eq + d) - dynamics(x_eq, u_eq - d)) / (2 * hu)
    # Central differences are O(h²); entries are O(10) for A and O(1e-3) for B.
    np.testing.assert_allclose(a, a_fd, rtol=0, atol=1e-7)
    np.testing.assert_allclose(b, b_fd, rtol=1e-6, atol=1e-12)


def test_jacobian_is_not_the_thesis_simplification():
    # docs/model.md §3: B = [0; I] of the thesis's eq. (70) is wrong; the true B has thrust and
    # torque gains.
    _, b = jacobians(0.0)
    assert b[8, 0] == pytest.approx(-ROLLING_SPIDER.ka / ROLLING_SPIDER.mass_kg)
    assert np.all(b[:8] == 0.0)


@pytest.mark.parametrize("yaw", YAWS)
def test_controllable_at_every_yaw(yaw):
    a, b = jacobians(yaw)
    # Scale the inputs by hover ω² so the rank test is numerically meaningful.
    bs = b * ROLLING_SPIDER.hover_omega_sq
    blocks = [bs]
    for _ in range(11):
        blocks.append(a @ blocks[-1])
    ctrb = np.hstack(blocks)
    assert np.linalg.matrix_rank(ctrb) == 12


def test_scalar_and_vector_dynamics_agree():
    rng = np.random.default_rng(1)
    c = PlantConstants()
    for _ in range(20):
        x = rng.normal(size=12) * 0.3
        u = ROLLING_SPIDER.hover_omega_sq * (1 + 0.2 * rng.normal(size=4))
        f = rng.normal(size=3) * 0.01
        np.testing.assert_allclose(dynamics_scalar(x, u, c, *f), dynamics(x, u, force_ned_n=f),
                                   rtol=1e-12, atol=1e-12)


def test_batched_dynamics_matches_loop():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(5, 12)) * 0.2
    u = ROLLING_SPIDER.hover_omega_sq * (1 + 0.1 * rng.normal(size=(5, 4)))
    batched = dynamics(x, u)
    for i in range(5):
        np.testing.assert_allclose(batched[i], dynamics(x[i], u[i]), rtol=1e-14)



def test_row_kernels_with_per_vehicle_airframes_match_the_scalar_path():
    """dynamics_rows/forcing_rows on (12, N) rows, airframe numbers per vehicle as (N,)
    arrays, plain and tiled (the batched simulator's form), equal dynamics_scalar per
    vehicle (rtol 1e-12: only the summation order of the rotor terms differs)."""
    from spider_hil.model import dynamics_rows, forcing_rows
    from spider_hil.sim import _BatchAirframe

    rng = np.random.default_rng(3)
    n = 7
    afs = [ROLLING_SPIDER.model_copy(update={
        "mass_kg": ROLLING_SPIDER.mass_kg * (1 + 0.1 * rng.uniform(-1, 1)),
        "ixx_kgm2": ROLLING_SPIDER.ixx_kgm2 * (1 + 0.1 * rng.uniform(-1, 1)),
        "izz_kgm2": ROLLING_SPIDER.izz_kgm2 * (1 + 0.1 * rng.uniform(-1, 1))})
        for _ in range(n)]
    x = rng.normal(size=(12, n)) * 0.4
    u = ROLLING_SPIDER.hover_omega_sq * (1 + 0.2 * rng.normal(size=(4, n)))
    per_vehicle = PlantConstants(_BatchAirframe(afs))
    for c in (per_vehicle, per_vehicle.tiled(n)):
        out = dynamics_rows(x, forcing_rows(u, c), c, np.empty((12, n)))
        for j in range(n):
            want = dynamics_scalar(x[:, j], u[:, j], PlantConstants(afs[j]))
            np.testing.assert_allclose(out[:, j], want, rtol=1e-12, atol=1e-9)
    # model.dynamics on (T, N, 12) with per-vehicle airframe arrays: vehicles on the last
    # batch axis, as the (N,) constants broadcast
    xt = rng.normal(size=(n, n, 12)) * 0.3  # T == N: a misaligned axis would not raise
    ut = ROLLING_SPIDER.hover_omega_sq * (1 + 0.2 * rng.normal(size=(n, n, 4)))
    from spider_hil.model import dynamics

    got = dynamics(xt, ut, _BatchAirframe(afs))
    for t in range(n):
        for j in range(n):
            want = dynamics_scalar(xt[t, j], ut[t, j], PlantConstants(afs[j]))
            np.testing.assert_allclose(got[t, j], want, rtol=1e-12, atol=1e-9)
    shared = PlantConstants(afs[0])
    for c in (shared, shared.tiled(n)):
        out = dynamics_rows(x, forcing_rows(u, c), c, np.empty((12, n)))
        for j in range(n):
            np.testing.assert_allclose(out[:, j], dynamics_scalar(x[:, j], u[:, j], shared),
                                       rtol=1e-12, atol=1e-9)

def test_ground_holds_a_landed_vehicle_and_stops_falling():
    x0, _ = hover_equilibrium(0.4, (0.0, 0.0, 0.0))
    x1, _ = plant_step(x0, np.zeros(4), 0.005)
    np.testing.assert_array_equal(x1, x0)
    falling = x0.copy()
    falling[2] = -0.001
    falling[8] = 2.0  # 2 m/s downward, 1 mm above the floor
    x2, _ = plant_step(falling, np.zeros(4), 0.005)
    assert x2[2] == 0.0 and x2[8] == 0.0


def test_both_rk4s_integrate_as_an_adaptive_solver_does():
    # independent oracle of model.rk4_scalar (scalar source: the simulators, the plant and
    # the numba kernels) and model.rk4_step (array source, RowsRK4): scipy's DOP853 at
    # 1e-12 over one 5 ms period of a tumbling vehicle under a force. Classical RK4's local
    # error is O(h⁵): 7e-12 m here with one step, 16× less per halving of h (fourth order;
    # the last halving, 3e-14, nears the oracle's own error, so only the first is timed)
    from scipy.integrate import solve_ivp

    c = PlantConstants()
    x0 = np.array([0.1, -0.2, -1.5, 0.3, -0.2, 1.0, 0.5, -0.4, 0.2, 2.0, -1.5, 0.7])
    u = np.array([3.3e6, 3.7e6, 3.4e6, 3.6e6])
    f = np.array([0.01, -0.02, 0.03])
    sol = solve_ivp(lambda t, x: dynamics(x, u, force_ned_n=f), (0.0, 0.005), x0,
                    method="DOP853", rtol=1e-13, atol=1e-13)
    want = sol.y[:, -1]
    errs = []
    for n in (1, 2, 4):
        got = np.array(rk4_scalar(tuple(x0), tuple(u), c, 0.005 / n, n, *f))
        errs.append(np.max(np.abs(got - want)))
        np.testing.assert_allclose(rk4_step(x0, u, 0.005, substeps=n, force_ned_n=f), got,
                                   rtol=0, atol=1e-13)
    assert errs[0] < 1e-10
    assert errs[0] / errs[1] > 10 and errs[2] < errs[1]  # fourth order (16×)


def _floor_oracle(x_prev, x_next, u, af, fz):
    """The floor rule of model.ground_contact's docstring, written out per vehicle."""
    on_floor = x_prev[2] >= -1e-9
    net_up = af.ka * sum(u) - (af.mass_kg * af.g_mps2 + fz)
    if on_floor and net_up <= 0.0:
        landed = np.array(x_prev, dtype=float)
    elif x_next[2] > 0.0:
        landed = np.array(x_next, dtype=float)
    else:
        return np.array(x_next, dtype=float)
    landed[[2, 3, 4]] = 0.0
    landed[6:] = 0.0
    return landed


def test_scalar_and_array_floor_agree_with_the_rule():
    # model.ground_contact_scalar (the scalar hot paths, compiled by the kernels) and
    # model.ground_contact (arrays) are two sources of one rule: equal to each other and to
    # the rule written out here, on vehicles resting, lifting off, touching down, flying
    rng = np.random.default_rng(3)
    af = ROLLING_SPIDER
    hover = af.hover_omega_sq
    for _ in range(200):
        x_prev = rng.normal(0, 0.3, 12)
        x_prev[2] = rng.choice([0.0, -1e-10, -0.002, -1.0])
        x_next = x_prev + rng.normal(0, 0.01, 12)
        u = hover * rng.uniform(0.0, 2.0, 4)
        fz = float(rng.choice([0.0, 0.05, -0.05]))
        force = np.array([0.0, 0.0, fz])
        want = _floor_oracle(x_prev, x_next, u, af, fz)
        got = np.array(ground_contact_scalar(tuple(x_prev), tuple(x_next), tuple(u), af.ka,
                                             af.mass_kg, af.g_mps2, fz))
        np.testing.assert_array_equal(got, ground_contact(x_prev, x_next, u, af, force))
        np.testing.assert_allclose(got, want, rtol=0, atol=0)


def test_rotor_limits_clip_command():
    x0, u_eq = hover_equilibrium(0.0, (0.0, 0.0, -1.0))
    big, _ = plant_step(x0, np.full(4, 1e9), 0.005)
    limit, _ = plant_step(x0, np.full(4, ROLLING_SPIDER.omega_sq_max), 0.005)
    np.testing.assert_array_equal(big, limit)


def test_motor_lag_slows_response():
    af = Airframe(motor_tau_s=0.02)
    x0, u_eq = hover_equilibrium(0.0, (0.0, 0.0, -1.0))
    w0 = np.sqrt(u_eq)
    _, w1 = plant_step(x0, u_eq * 1.5, 0.005, af, omega_radps=w0)
    target = np.sqrt(u_eq * 1.5)
    frac = (w1 - w0) / (target - w0)
    np.testing.assert_allclose(frac, 1 - math.exp(-0.005 / 0.02), rtol=1e-12)


def test_airframe_is_frozen_and_validated():
    with pytest.raises(ValueError):
        ROLLING_SPIDER.mass_kg = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="mass_kg"):
        Airframe(mass_kg=-1.0)
    with pytest.raises(ValueError):
        Airframe(mass_kg=float("nan"))


def test_angle_helpers():
    assert wrap_to_pi(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_to_2pi(-0.1) == pytest.approx(2 * math.pi - 0.1)
    np.testing.assert_allclose(wrap_to_pi(np.array([0.0, 7.0])), [0.0, 7.0 - 2 * math.pi])
    for angles in [(0.1, -0.2, 2.5), (-0.3, 0.4, -1.0)]:
        back = q_wxyz_to_euler(euler_to_q_wxyz(*angles))
        np.testing.assert_allclose(back, angles, atol=1e-12)
        # Quaternion and rotation matrix agree (NED ← FRD).
        w, x, y, z = euler_to_q_wxyz(*angles)
        rq = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])
        np.testing.assert_allclose(rq, rotation_ned_frd(*angles), atol=1e-12)


def test_core_imports_no_network_code():
    """spider_hil's own modules never import network code; importing all of them loads none,
    nor the packages around the core (their verbs come in through entry points)."""
    import ast
    import pathlib
    import subprocess
    import sys

    banned = {"socket", "zenoh", "pymavlink", "asyncio", "selectors", "ssl", "socketserver"}
    root = pathlib.Path(__file__).resolve().parents[1] / "spider_hil"
    offenders = []
    for path in root.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            offenders += [f"{path.name}: {n}" for n in names if n.split(".")[0] in banned]
            # an import by name (importlib.import_module, __import__) hides from this scan
            if isinstance(node, ast.Call) and getattr(node.func, "attr",
                                                      getattr(node.func, "id", None)) in (
                    "import_module", "__import__"):
                offenders.append(f"{path.name}:{node.lineno}: import by name")
    assert offenders == []
    code = (
        "import pkgutil, sys, spider_hil\n"
        "for m in pkgutil.walk_packages(spider_hil.__path__, 'spider_hil.'):\n"
        "    if m.name != 'spider_hil.__main__':\n"
        "        __import__(m.name)\n"
        "bad = [m for m in ('zenoh', 'pymavlink', 'spider_link', 'sim_backend', 'bridge')\n"
        "       if m in sys.modules]\n"
        "print(bad); sys.exit(1 if bad else 0)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr

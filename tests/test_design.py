"""Tracking design (docs/design.md §1): accuracy of the LQR solution on every preset."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
import scipy.linalg

from spider_hil.design import (
    DesignError,
    RiccatiError,
    dare_residual,
    design_tracking,
    solve_dare_doubling,
    solve_dlqr_refined,
)
from spider_hil.presets import PRESETS


def _scaled(d):
    s = float(d.u_bar[0])
    return d.gamma * s, d.R * s * s, s


def _cost_p(d, k):
    """P of the quadratic cost of u = −K x (rad²/s² units), or None if unstable."""
    acl = d.phi - d.gamma @ k
    if np.max(np.abs(np.linalg.eigvals(acl))) >= 1:
        return None
    return scipy.linalg.solve_discrete_lyapunov(acl.T, d.Q + k.T @ d.R @ k)


@pytest.mark.parametrize("name", list(PRESETS))
def test_design_is_the_accurate_riccati_solution(name):
    pr = PRESETS[name]
    d = design_tracking(pr.yaw_rad, pr.Q, pr.R)
    gv, rv, s = _scaled(d)
    # Closed loop stable.
    assert d.spectral_radius < 1.0
    # Riccati residual of our P at roundoff (relative, scaled inputs): 1e-12 is ~1e4 ulp.
    p = _cost_p(d, d.K)
    assert dare_residual(d.phi, gv, d.Q, rv, p) < 1e-12
    assert d.dare_residual < 1e-12
    # python-control (scipy backend, unscaled) lands on the same optimum to 1e-8 relative.
    kc, _, _ = control.dlqr(d.phi, d.gamma, d.Q, d.R, method="scipy")
    assert np.linalg.norm(d.K - kc) / np.linalg.norm(kc) < 1e-8
    # Optimality: our cost matrix is ≤ (in the trace) any nearby gain's (a stationary
    # minimum: first-order change zero, so perturbations of 1e-3 raise it by ~1e-6).
    rng = np.random.default_rng(1)
    t0 = np.trace(p)
    for _ in range(3):
        kp = d.K * (1 + 1e-3 * rng.standard_normal(d.K.shape))
        pp = _cost_p(d, kp)
        assert pp is None or np.trace(pp) >= t0 * (1 - 1e-10)


@pytest.mark.parametrize("name", list(PRESETS))
def test_doubling_start_solves_every_preset_without_reordering(name):
    """The chain's first cold start (SDA) alone is at roundoff; Newton keeps it there."""
    pr = PRESETS[name]
    d = design_tracking(pr.yaw_rad, pr.Q, pr.R)
    gv, rv, s = _scaled(d)
    p_sda, iters = solve_dare_doubling(d.phi, gv, d.Q, rv)
    # ρ^(2^k) convergence: ≤ 24 doublings even for step-1's ρ = 1 − 1.3e-4 (measured 15–18)
    assert iters <= 24
    assert dare_residual(d.phi, gv, d.Q, rv, p_sda) < 1e-14
    k_sda = np.linalg.solve(rv + gv.T @ p_sda @ gv, gv.T @ p_sda @ d.phi) * s
    assert np.linalg.norm(k_sda - d.K) / np.linalg.norm(d.K) < 1e-9


def test_every_start_of_the_chain_lands_on_one_fixed_point(monkeypatch):
    """Doubling, scipy's DARE (where this BLAS kernel lets it solve) and python-control's
    unscaled balanced solve, each refined, give the same gain."""
    import spider_hil.design as design_mod

    pr = PRESETS["step-1"]
    d = design_tracking(pr.yaw_rad, pr.Q, pr.R)
    gv, rv, s = _scaled(d)
    kc, _, _ = control.dlqr(d.phi, d.gamma, d.Q, d.R, method="scipy")
    k_ref, _, _, _ = solve_dlqr_refined(d.phi, gv, d.Q, rv, kc / s)
    assert np.linalg.norm(k_ref * s - d.K) / np.linalg.norm(d.K) < 1e-9
    # Without the doubling start the chain goes on to scipy's DARE (balanced, then not).
    # Which of the two outcomes applies is this BLAS kernel's (issue 13: scipy's QZ
    # reordering fails on step-1 under Haswell): ask scipy directly, then hold the chain to
    # that outcome.
    scipy_solves = _scipy_dare_solves(d.phi, gv, d.Q, rv)
    monkeypatch.setattr(design_mod, "solve_dare_doubling",
                        lambda *a, **k: (_ for _ in ()).throw(np.linalg.LinAlgError("off")))
    if scipy_solves:
        k_sc, _, res, _ = solve_dlqr_refined(d.phi, gv, d.Q, rv)
        assert res < 1e-12
        assert np.linalg.norm(k_sc * s - d.K) / np.linalg.norm(d.K) < 1e-9
    else:  # this kernel's QZ reordering fails both ways: the chain says so, start by start
        with pytest.raises(design_mod.RiccatiError) as err:
            solve_dlqr_refined(d.phi, gv, d.Q, rv)
        assert err.value.attempts[0] == ("doubling", "LinAlgError: off")
        assert [a[0] for a in err.value.attempts] == ["doubling", "scipy-dare",
                                                      "scipy-dare-unbalanced"]


def _scipy_dare_solves(phi, gamma, q, r) -> bool:
    """Whether ``scipy.linalg.solve_discrete_are`` (balanced or not) returns under this
    BLAS kernel rather than raising."""
    for balanced in (True, False):
        try:
            scipy.linalg.solve_discrete_are(phi, gamma, q, r, balanced=balanced)
            return True
        except (np.linalg.LinAlgError, ValueError):
            pass
    return False


def test_ill_posed_weights_name_the_weights_and_the_residual():
    """No integrator weight on ψ: the ψ integrator is undetectable, no stabilising LQR."""
    q = [0.0] * 12 + [1.0, 1.0, 1.0, 0.0]
    with pytest.raises(DesignError) as ei:
        design_tracking(0.3, q, [1.0] * 4)
    err = ei.value
    msg = str(err)
    assert err.q_diag == tuple(q) and err.r_diag == (1.0,) * 4 and err.yaw_rad == 0.3
    assert "Q diag [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 0]" in msg
    assert "R diag [1, 1, 1, 1]" in msg and "ψ = 0.3 rad" in msg
    assert "residual" in msg and "integrator weight" in msg
    # every start is listed with its reason; no bare LAPACK message alone
    assert [a[0] for a in err.attempts][:1] == ["doubling"]
    assert isinstance(err, ValueError) and isinstance(err.__cause__, RiccatiError)


def test_doubling_refuses_a_problem_it_cannot_converge_on():
    pr = PRESETS["step-4"]
    d = design_tracking(pr.yaw_rad, pr.Q, pr.R)
    gv, rv, _ = _scaled(d)
    with pytest.raises(np.linalg.LinAlgError, match="did not converge in 3 steps"):
        solve_dare_doubling(d.phi, gv, d.Q, rv, max_iter=3)


def test_warm_start_gives_the_same_design():
    pr = PRESETS["schedule"]
    d0 = design_tracking(0.0, pr.Q, pr.R)
    cold = design_tracking(math.radians(7), pr.Q, pr.R)
    warm = design_tracking(math.radians(7), pr.Q, pr.R, k_init=d0.K)
    assert np.linalg.norm(warm.K - cold.K) / np.linalg.norm(cold.K) < 1e-9
    # An unstabilising guess is ignored (falls back to the DARE), not propagated.
    bad = design_tracking(math.radians(7), pr.Q, pr.R, k_init=-d0.K)
    assert np.linalg.norm(bad.K - cold.K) / np.linalg.norm(cold.K) < 1e-9


def test_design_fields_and_sign_convention():
    pr = PRESETS["step-4"]
    d = design_tracking(pr.yaw_rad, pr.Q, pr.R)
    assert d.K1.shape == (4, 12) and d.K2.shape == (4, 4)
    assert d.phi.shape == (16, 16) and d.gamma.shape == (16, 4)
    assert d.x_bar[2] == -2.0 and d.x_bar[5] == pytest.approx(math.pi / 6)
    assert np.allclose(d.phi_cl, d.phi - d.gamma @ np.hstack([d.K1, d.K2]))


def test_bad_weights_raise():
    with pytest.raises(ValueError, match="16"):
        design_tracking(0.0, np.ones(15), np.ones(4))
    with pytest.raises(ValueError, match="NaN"):
        design_tracking(0.0, [math.nan] + [1.0] * 15, np.ones(4))
    with pytest.raises(ValueError, match="symmetric"):
        q = np.eye(16)
        q[0, 1] = 1.0
        design_tracking(0.0, q, np.ones(4))


def test_rotated_discretisation_equals_direct_expm():
    from spider_hil.design import augmented_model, discretize_zoh, discretized_at_yaw

    for psi in (0.0, 0.5, math.pi / 6, 3.0, -2.0):
        phi, gamma = discretize_zoh(*augmented_model(psi), 0.005)
        phi_r, gamma_r = discretized_at_yaw(psi, period_s=0.005)
        # identity Φ(ψ) = T Φ(0) Tᵀ holds exactly; 1e-13 allows for roundoff
        assert np.allclose(phi_r, phi, rtol=0, atol=1e-13)
        assert np.allclose(gamma_r, gamma, rtol=1e-12, atol=1e-20)


@pytest.mark.parametrize("name", ["step-1", "schedule"])
def test_refined_gain_is_insensitive_to_roundoff_in_phi(name):
    """The LQR problem is well conditioned; only the plain solver was not."""
    pr = PRESETS[name]
    d = design_tracking(pr.yaw_rad, pr.Q, pr.R)
    gv, rv, s = _scaled(d)
    rng = np.random.default_rng(7)
    phi_p = d.phi * (1 + 1e-14 * rng.standard_normal(d.phi.shape))
    k_p, _, res, _ = solve_dlqr_refined(phi_p, gv, d.Q, rv)
    # 1e-14 relative perturbation of Φ moves the refined K by < 1e-9 (measured ~4e-11)
    assert np.linalg.norm(k_p * s - d.K) / np.linalg.norm(d.K) < 1e-9
    assert res < 1e-12

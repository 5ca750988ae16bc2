"""H∞ norms and stability robustness (docs/design.md §2)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scipy.optimize

from spider_hil.design import design_tracking
from spider_hil.presets import PRESETS
from spider_hil.robustness import (
    hinf_norm,
    hinf_norm_detail,
    margins_from_deltas,
    robustness,
    robustness_from_matrices,
    sigma_max_discrete,
)


def _dense_reference(a, b, c, d, n=20000):
    """Dense log-spaced sweep of θ ∈ [1e-7, π] plus 0, then a bounded 1-D maximisation
    between the neighbours of the sweep maximum."""
    th = np.concatenate([[0.0], np.geomspace(1e-7, math.pi, n)])
    s = np.concatenate([sigma_max_discrete(a, b, c, d, th[i:i + 2500])
                        for i in range(0, th.size, 2500)])
    i = int(np.argmax(s))
    res = scipy.optimize.minimize_scalar(
        lambda t: -float(sigma_max_discrete(a, b, c, d, t)),
        bounds=(th[max(i - 1, 0)], th[min(i + 1, th.size - 1)]), method="bounded",
        options={"xatol": 1e-13})
    return max(float(s[i]), -float(res.fun))


@pytest.mark.parametrize("name", list(PRESETS))
def test_hinf_matches_refined_dense_sweep_on_every_preset(name):
    pr = PRESETS[name]
    d = design_tracking(pr.yaw_rad, pr.Q, pr.R)
    s = float(d.u_bar[0])
    a, g, k = d.phi_cl, d.gamma * s, d.K / s
    for c, dd in ((k, np.zeros((4, 4))), (-k, np.eye(4))):
        ours = hinf_norm(a, g, c, dd, d.period_s)
        ref = _dense_reference(a, g, c, dd)
        # docs/design.md §2 asks for relative error < 1e-3; the level-set method certifies 2e-6.
        assert abs(ours - ref) / ref < 1e-3
        # and it is never below a sampled value by more than roundoff (it is a sup)
        assert ours >= ref * (1 - 1e-9)


def test_hinf_known_first_order():
    # G(z) = b/(z − a), 0 < a < 1: peak at z = 1, ‖G‖∞ = |b|/(1 − a) exactly.
    for a, b in ((0.5, 2.0), (0.999, 0.1), (-0.9, 1.0)):
        expect = abs(b) / (1 - abs(a))
        got = hinf_norm(np.array([[a]]), np.array([[b]]), np.array([[1.0]]), None, 0.01)
        assert got == pytest.approx(expect, rel=1e-9)  # tolerance: roundoff


def test_hinf_known_allpass_and_mimo_block_diagonal():
    # All-pass c (1 − a z)/(z − a) has |G| = c at every frequency: a flat "peak".
    a = 0.7
    c = 3.0
    # realisation: G = c(−a) + c (1 − a²)/(z − a)
    ap = hinf_norm(np.array([[a]]), np.array([[1.0]]), np.array([[c * (1 - a * a)]]),
                   np.array([[-c * a]]))
    assert ap == pytest.approx(c, rel=1e-6)  # tolerance: the level-set rtol 1e-6
    # Block-diagonal MIMO: the norm is the largest block's; a resonance at θ0 with pole
    # radius 0.9995 (narrow peak a coarse grid misses) next to a first-order block.
    r, th0 = 0.9995, 0.3
    ar = r * np.array([[math.cos(th0), -math.sin(th0)], [math.sin(th0), math.cos(th0)]])
    A = np.zeros((3, 3))
    A[:2, :2] = ar
    A[2, 2] = 0.5
    B = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    res = hinf_norm_detail(A, B, C)
    ref_res = _dense_reference(ar, np.array([[1.0], [0.0]]), np.array([[1.0, 0.0]]),
                               np.zeros((1, 1)), n=60000)
    assert res.norm == pytest.approx(max(ref_res, 2.0), rel=1e-6)
    assert res.norm > 100.0 and abs(res.theta_peak_rad - th0) < 1e-3


def test_hinf_refuses_unstable_and_bad_shapes():
    with pytest.raises(ValueError, match="stable"):
        hinf_norm(np.array([[1.01]]), np.ones((1, 1)), np.ones((1, 1)))
    with pytest.raises(ValueError, match="shapes"):
        hinf_norm(np.eye(2) * 0.5, np.ones((2, 1)), np.ones((1, 3)))


def test_theta_hint_never_changes_the_answer():
    pr = PRESETS["step-4"]
    d = design_tracking(pr.yaw_rad, pr.Q, pr.R)
    base = robustness(d)
    for hint in (0.0, 1.0, math.pi):  # wrong hints: slower, same certified value
        rb = robustness_from_matrices(d.phi, d.gamma, d.K, float(d.u_bar[0]), (hint, hint))
        assert rb.hinf_h1 == pytest.approx(base.hinf_h1, rel=2e-5)  # 2 × rtol 1e-5
        assert rb.hinf_h2 == pytest.approx(base.hinf_h2, rel=2e-5)


def test_input_scaling_does_not_change_norms():
    pr = PRESETS["step-2"]
    d = design_tracking(pr.yaw_rad, pr.Q, pr.R)
    a = robustness_from_matrices(d.phi, d.gamma, d.K, float(d.u_bar[0]))
    b = robustness_from_matrices(d.phi, d.gamma, d.K, 1000.0)
    assert a.delta1 == pytest.approx(b.delta1, rel=1e-5)  # tolerance: 2 × level-set rtol
    assert a.delta2 == pytest.approx(b.delta2, rel=1e-5)


def test_robustness_of_step4_and_margin_formulas():
    pr = PRESETS["step-4"]
    rb = robustness(design_tracking(pr.yaw_rad, pr.Q, pr.R))
    assert 0 < rb.spectral_radius < 1
    assert rb.delta1 == pytest.approx(1 / rb.hinf_h1) and rb.delta2 == pytest.approx(
        1 / rb.hinf_h2)
    ugm = max(1 + rb.delta1, 1 / (1 - rb.delta2))
    lgm = min(1 - rb.delta1, 1 / (1 + rb.delta2))
    pm = max(2 * math.asin(rb.delta1 / 2), 2 * math.asin(rb.delta2 / 2))
    assert rb.ugm_db == pytest.approx(20 * math.log10(ugm))
    assert rb.lgm_db == pytest.approx(20 * math.log10(lgm))
    assert rb.pm_deg == pytest.approx(math.degrees(pm))


def test_margin_edge_cases_are_json_safe():
    ugm, lgm, pm = margins_from_deltas(1.0, 1.0)
    assert ugm == math.inf and lgm == -math.inf and pm == pytest.approx(60.0)
    ugm, lgm, pm = margins_from_deltas(2.5, 0.2)
    assert lgm == -math.inf and pm == pytest.approx(180.0)  # asin argument capped at 1
    assert math.isfinite(ugm)
    from spider_hil.robustness import Robustness

    rb = Robustness(0.5, 1.2, 1.0, *margins_from_deltas(1.2, 1.0), 1 / 1.2, 1.0, 0.1, 0.2)
    text = json.dumps(rb.to_json_dict(), allow_nan=False)
    assert json.loads(text)["ugm_db"] is None and json.loads(text)["lgm_db"] is None


def test_unstable_loop_reports_no_margins():
    pr = PRESETS["step-4"]
    d = design_tracking(pr.yaw_rad, pr.Q, pr.R)
    rb = robustness_from_matrices(d.phi, d.gamma, -d.K, float(d.u_bar[0]))
    assert rb.spectral_radius > 1 and rb.delta1 == 0.0 and rb.delta2 == 0.0


def test_batched_norms_equal_scalar_norms():
    from spider_hil.robustness import robustness_batch

    designs = [design_tracking(psi, PRESETS[n].Q, PRESETS[n].R)
               for n, psi in (("step-1", 0.1), ("schedule", 0.0), ("schedule", 2.0),
                              ("step-3", -1.0))]
    phi = np.array([d.phi for d in designs])
    gamma = np.array([d.gamma for d in designs])
    k = np.array([d.K for d in designs])
    k[3] = -k[3]  # an unstable loop in the batch
    out = robustness_batch(phi, gamma, k, float(designs[0].u_bar[0]))
    for i, d in enumerate(designs[:3]):
        rb = robustness(d)
        # both certified to 2e-5 relative (rtol 1e-5)
        assert out["delta1"][i] == pytest.approx(rb.delta1, rel=4e-5)
        assert out["delta2"][i] == pytest.approx(rb.delta2, rel=4e-5)
        assert out["spectral_radius"][i] == pytest.approx(rb.spectral_radius, rel=1e-12)
    assert out["spectral_radius"][3] > 1 and out["delta1"][3] == 0.0

"""Stability robustness of a tracking design (docs/design.md §2): accurate H∞ norms, δ1, δ2,
margins.

The loop is broken at the plant input. With ``Φ_cl = Φ − Γ K``::

    H1(z) = K (zI − Φ_cl)⁻¹ Γ        H2(z) = I − H1(z)
    δ1 = 1 / ‖H1‖∞                    δ2 = 1 / ‖H2‖∞

H∞ norms of discrete systems are computed by :func:`hinf_norm`: a cheap frequency sweep for
a lower bound, a local refinement of the best peak, then the Bruinsma–Steinbuch level-set
iteration on the bilinear-transformed system (``z = (1 + s)/(1 − s)`` maps the unit circle
onto the imaginary axis, so ``‖G_d‖∞ = ‖G_c‖∞``), which certifies the result: on return
``lower ≤ ‖G‖∞ ≤ lower (1 + 2 rtol)``.

The gains are in rad²/s² per state unit; a scalar scaling of the inputs (``v = u / ū``,
so ``Γ_v = Γ ū`` and ``K_v = K / ū``) leaves H1 and H2 exactly unchanged
(``K_v (zI − Φ_cl)⁻¹ Γ_v = K (zI − Φ_cl)⁻¹ Γ``), and is far better scaled numerically.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["hinf_norm", "HinfResult", "hinf_norm_detail", "hinf_norm_batch", "Robustness",
           "robustness", "robustness_batch",
           "margins_from_deltas", "sigma_max_discrete"]


def sigma_max_discrete(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray,
                       theta_rad) -> np.ndarray:
    """Largest singular value of ``G(e^{jθ}) = C (e^{jθ} I − A)⁻¹ B + D``.

    Parameters
    ----------
    a : ndarray, shape (n, n)
    b : ndarray, shape (n, m)
    c : ndarray, shape (p, n)
    d : ndarray, shape (p, m)
    theta_rad : float or ndarray, shape (k,)
        Normalised frequencies θ = ω T (rad per sample), in [0, π].

    Returns
    -------
    ndarray, shape (k,) (or a 0-d array for a scalar θ)
    """
    th = np.atleast_1d(np.asarray(theta_rad, dtype=float))
    n = a.shape[0]
    z = np.exp(1j * th)
    m = z[:, None, None] * np.eye(n) - a[None]
    x = np.linalg.solve(m, np.broadcast_to(b.astype(complex), (th.size,) + b.shape))
    g = c[None] @ x + d[None]
    s = np.linalg.svd(g, compute_uv=False)[:, 0]
    return s if np.ndim(theta_rad) else s[0]


def _bilinear(a, b, c, d, poles):
    """Discrete → continuous with ``z = (1 + s)/(1 − s)``; ``G_c(jω) = G_d(e^{jθ})``,
    ``ω = tan(θ/2)``."""
    n = a.shape[0]
    api = a + np.eye(n)
    if np.min(np.abs(poles + 1.0)) < 1e-9:
        raise np.linalg.LinAlgError("A has an eigenvalue at z = -1; bilinear map undefined")
    inv_b = np.linalg.solve(api, b)
    c_inv = np.linalg.solve(api.T, c.T).T
    ac = np.linalg.solve(api, a - np.eye(n))
    bc = math.sqrt(2.0) * inv_b
    cc = math.sqrt(2.0) * c_inv
    dc = d - c @ inv_b
    return ac, bc, cc, dc


def _hamiltonian_axis_freqs(ac, bc, cc, dc, gamma: float) -> np.ndarray:
    """Frequencies ω ≥ 0 where ``γ`` is a singular value of ``G_c(jω)``: the (numerically)
    purely imaginary eigenvalues of the Hamiltonian of level ``γ`` (requires γ > σ̄(D))."""
    m = bc.shape[1]
    p = cc.shape[0]
    r = gamma**2 * np.eye(m) - dc.T @ dc
    s = gamma**2 * np.eye(p) - dc @ dc.T
    r_inv_bt = np.linalg.solve(r, bc.T)
    r_inv_dtc = np.linalg.solve(r, dc.T @ cc)
    a11 = ac + bc @ r_inv_dtc
    h = np.block([[a11, bc @ r_inv_bt],
                  [-gamma**2 * cc.T @ np.linalg.solve(s, cc), -a11.T]])
    ev = np.linalg.eigvals(h)
    scale = max(1.0, float(np.max(np.abs(ev))))
    on_axis = ev[(np.abs(ev.real) < 1e-8 * scale) & (ev.imag >= 0.0)]
    return np.sort(on_axis.imag)


@dataclass(frozen=True)
class HinfResult:
    """Result of :func:`hinf_norm_detail`.

    Attributes
    ----------
    norm : float
        ‖G‖∞ (the certified lower bound; the true value is at most ``norm (1 + 2 rtol)``).
    theta_peak_rad : float
        Normalised frequency θ (rad/sample) of the peak.
    iterations : int
        Level-set (Hamiltonian) iterations used.
    """

    norm: float
    theta_peak_rad: float
    iterations: int


class _Sigma:
    """Batched ``σ̄(G(e^{jθ}))``: through the eigendecomposition of A when it is well
    conditioned (cheap for many θ), else by direct solves."""

    def __init__(self, a, b, c, d, eig=None):
        self.a, self.b, self.c, self.d = a, b, c, d
        lam, v = np.linalg.eig(a) if eig is None else eig
        self.diag = bool(np.linalg.cond(v) < 1e8)
        self.poles = lam
        if self.diag:
            self.lam = lam
            self.cv = c @ v
            self.vib = np.linalg.solve(v, b)

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        th = np.atleast_1d(np.asarray(theta, dtype=float))
        if not self.diag:
            return np.atleast_1d(sigma_max_discrete(self.a, self.b, self.c, self.d, th))
        w = 1.0 / (np.exp(1j * th)[:, None] - self.lam[None, :])      # (k, n)
        g = (self.cv[None] * w[:, None, :]) @ self.vib[None] + self.d[None]
        gh_g = np.conj(np.swapaxes(g, 1, 2)) @ g if g.shape[1] >= g.shape[2] else \
            g @ np.conj(np.swapaxes(g, 1, 2))
        return np.sqrt(np.maximum(np.linalg.eigvalsh(gh_g)[:, -1], 0.0))

    def exact(self, theta: float) -> float:
        return float(sigma_max_discrete(self.a, self.b, self.c, self.d, float(theta)))


def _zoom_peak(sig: _Sigma, lo: float, hi: float, points: int = 25, rounds: int = 3
               ) -> tuple[float, float]:
    """Local maximisation of σ̄ on [lo, hi]: repeated batched grids (each round shrinks the
    bracket to the two cells around the best point), then a parabolic vertex step.

    Returns ``(θ, σ̄(θ))`` with σ̄ evaluated by a direct solve (a true lower bound).
    """
    t = np.linspace(lo, hi, points)
    s = sig(t)
    for _ in range(rounds):
        i = int(np.argmax(s))
        step = (hi - lo) / (points - 1)
        lo, hi = max(0.0, float(t[i]) - step), min(math.pi, float(t[i]) + step)
        t = np.linspace(lo, hi, points)
        s = sig(t)
    i = int(np.argmax(s))
    best_t = float(t[i])
    if 0 < i < points - 1:
        y0, y1, y2 = s[i - 1], s[i], s[i + 1]
        den = y0 - 2.0 * y1 + y2
        if den < 0.0:
            cand = best_t + 0.5 * (y0 - y2) / den * (t[1] - t[0])
            vals = [sig.exact(best_t), sig.exact(cand)]
            return (best_t, vals[0]) if vals[0] >= vals[1] else (float(cand), vals[1])
    return best_t, sig.exact(best_t)


def hinf_norm_detail(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray | None = None,
                     dt: float = 1.0, rtol: float = 1e-6, max_iter: int = 50,
                     theta_hint_rad: float | None = None, eig=None) -> HinfResult:
    """H∞ norm of a stable discrete system, with the peak frequency.

    Parameters
    ----------
    a, b, c, d : ndarray
        Shapes (n, n), (n, m), (p, n), (p, m); ``d=None`` means zero.
    dt : float
        Sample time (s); only validated (the norm does not depend on it).
    rtol : float
        Level-set tolerance: the result is within a factor ``1 + 2 rtol`` of the true norm.
    max_iter : int
        Cap on the level-set iterations.
    theta_hint_rad : float, optional
        Where the peak probably is (e.g. the neighbouring design's peak in a table build):
        replaces the initial sweep by a local search there. The level-set iteration still
        certifies the result, so a wrong hint costs time, never accuracy.
    eig : tuple of ndarray, optional
        ``np.linalg.eig(a)`` if already computed (saves time when several systems share A).

    Returns
    -------
    HinfResult

    Raises
    ------
    ValueError
        If the system is not stable (spectral radius ≥ 1) or shapes disagree.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c = np.asarray(c, dtype=float)
    n, m = b.shape
    p = c.shape[0]
    d = np.zeros((p, m)) if d is None else np.asarray(d, dtype=float)
    if a.shape != (n, n) or c.shape != (p, n) or d.shape != (p, m):
        raise ValueError(f"inconsistent shapes A{a.shape} B{b.shape} C{c.shape} D{d.shape}")
    if not dt > 0:
        raise ValueError("dt must be > 0")
    sig = _Sigma(a, b, c, d, eig)
    poles = sig.poles
    if np.max(np.abs(poles)) >= 1.0:
        raise ValueError("hinf_norm needs a stable system (spectral radius < 1)")

    # 1. Lower bound: a log-spaced sweep plus the pole angles, then a local zoom.
    pole_th = np.abs(np.angle(poles))
    if theta_hint_rad is not None:
        h = min(max(float(theta_hint_rad), 0.0), math.pi)
        grid = np.array([0.0, max(0.0, 0.9 * h - 1e-6), h, min(math.pi, 1.1 * h + 1e-6),
                         math.pi])
    else:
        grid = np.unique(np.concatenate([[0.0, math.pi], np.geomspace(1e-5, math.pi, 40),
                                         pole_th]))
    s = sig(grid)
    i = int(np.argmax(s))
    th_best, lb = _zoom_peak(sig, float(grid[max(i - 1, 0)]),
                             float(grid[min(i + 1, grid.size - 1)]),
                             rounds=2 if theta_hint_rad is not None else 3)
    lb = max(lb, float(s[i]) if not sig.diag else 0.0)

    # 2. Bruinsma–Steinbuch level sets on the bilinear-transformed system.
    ac, bc, cc, dc = _bilinear(a, b, c, d, poles)
    lb = max(lb, float(np.linalg.norm(dc, 2)))
    it = 0
    while it < max_iter:
        it += 1
        w = _hamiltonian_axis_freqs(ac, bc, cc, dc, (1.0 + 2.0 * rtol) * lb)
        if w.size == 0:
            break
        th = 2.0 * np.arctan(w)
        # Candidate peaks: the midpoints between consecutive crossings (and the crossings).
        pts = np.concatenate([th, 0.5 * (th[:-1] + th[1:])]) if th.size > 1 else th
        sp = sig(pts)
        j = int(np.argmax(sp))
        t0 = float(pts[j])
        below, above = th[th < t0], th[th > t0]
        lo = float(below.max()) if below.size else max(0.0, t0 - 1e-3)
        hi = float(above.min()) if above.size else min(math.pi, t0 + 1e-3)
        t1, v1 = _zoom_peak(sig, lo, hi)
        if v1 <= lb:
            break  # crossings from roundoff at the level we already hold
        th_best, lb = t1, v1
    return HinfResult(norm=float(lb), theta_peak_rad=float(th_best), iterations=it)


def hinf_norm(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray | None = None,
              dt: float = 1.0) -> float:
    """H∞ norm ``sup_θ σ̄(C (e^{jθ} I − A)⁻¹ B + D)`` of a stable discrete system.

    Relative error below 1e-6 (certified by the level-set test; see module docstring).

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    C : ndarray, shape (p, n)
    D : ndarray, shape (p, m) or None
    dt : float
        Sample time (s).

    Returns
    -------
    float
    """
    return hinf_norm_detail(A, B, C, D, dt).norm


def margins_from_deltas(delta1: float, delta2: float) -> tuple[float, float, float]:
    """Guaranteed simultaneous per-channel margins from δ1, δ2 (docs/design.md §2).

    ``UGM ≥ max(1 + δ1, 1/(1 − δ2))``, ``LGM ≤ min(1 − δ1, 1/(1 + δ2))``,
    ``PM ≥ max(2 asin(δ1/2), 2 asin(δ2/2))``.

    Returns
    -------
    ugm_db : float
        ``+inf`` when δ2 ≥ 1 (any gain increase tolerated).
    lgm_db : float
        ``-inf`` when δ1 ≥ 1 (gain may drop to zero).
    pm_deg : float
        Capped at 180 when a δ ≥ 2.
    """
    ugm = max(1.0 + delta1, 1.0 / (1.0 - delta2) if delta2 < 1.0 else math.inf)
    lgm = min(1.0 - delta1 if delta1 < 1.0 else 0.0, 1.0 / (1.0 + delta2))
    ugm_db = 20.0 * math.log10(ugm) if math.isfinite(ugm) else math.inf
    lgm_db = 20.0 * math.log10(lgm) if lgm > 0.0 else -math.inf
    pm = max(2.0 * math.asin(min(delta1 / 2.0, 1.0)), 2.0 * math.asin(min(delta2 / 2.0, 1.0)))
    return ugm_db, lgm_db, math.degrees(pm)


@dataclass(frozen=True)
class Robustness:
    """Robustness figures of one design (docs/design.md §2).

    Attributes
    ----------
    spectral_radius : float
        max |eig(Φ_cl)|.
    delta1 : float
        1 / ‖H1‖∞.
    delta2 : float
        1 / ‖H2‖∞.
    ugm_db : float
        Guaranteed upper gain margin (dB); ``inf`` if unbounded.
    lgm_db : float
        Guaranteed lower gain margin (dB, ≤ 0); ``-inf`` if the gain may drop to zero.
    pm_deg : float
        Guaranteed phase margin (degrees).
    hinf_h1, hinf_h2 : float
        ‖H1‖∞, ‖H2‖∞.
    theta_peak_h1_rad, theta_peak_h2_rad : float
        Normalised frequencies θ = ωT (rad/sample) of the two peaks.
    """

    spectral_radius: float
    delta1: float
    delta2: float
    ugm_db: float
    lgm_db: float
    pm_deg: float
    hinf_h1: float
    hinf_h2: float
    theta_peak_h1_rad: float
    theta_peak_h2_rad: float

    def to_json_dict(self) -> dict:
        """Plain dict safe for strict JSON: infinite margins become ``None`` (= unbounded)."""
        return {k: (v if math.isfinite(v) else None) for k, v in asdict(self).items()}


def robustness_from_matrices(phi: np.ndarray, gamma: np.ndarray, k: np.ndarray,
                             u_scale: float = 1.0,
                             theta_hints: tuple[float | None, float | None] = (None, None)
                             ) -> Robustness:
    """:class:`Robustness` of ``u = −K x`` on ``x⁺ = Φ x + Γ u``.

    Parameters
    ----------
    phi : ndarray, shape (n, n)
    gamma : ndarray, shape (n, m)
    k : ndarray, shape (m, n)
    u_scale : float
        Scalar input scaling used for conditioning (``Γ_v = Γ s``, ``K_v = K / s``); it does
        not change the norms.
    theta_hints : (float or None, float or None)
        Peak-frequency hints for H1 and H2 (see :func:`hinf_norm_detail`).
    """
    gv = gamma * u_scale
    kv = k / u_scale
    acl = phi - gv @ kv
    eig = np.linalg.eig(acl)
    rho = float(np.max(np.abs(eig[0])))
    if rho >= 1.0:
        nan = math.nan
        return Robustness(rho, 0.0, 0.0, 0.0, 0.0, 0.0, nan, nan, nan, nan)
    m = gv.shape[1]
    # rtol 1e-5: certified to 2e-5 relative, 50x inside the 1e-3 that docs/design.md §2 asks for.
    r1 = hinf_norm_detail(acl, gv, kv, None, rtol=1e-5, eig=eig,
                          theta_hint_rad=theta_hints[0])
    r2 = hinf_norm_detail(acl, gv, -kv, np.eye(m), rtol=1e-5, eig=eig,
                          theta_hint_rad=theta_hints[1])
    h1, h2 = r1.norm, r2.norm
    d1, d2 = 1.0 / h1, 1.0 / h2
    ugm, lgm, pm = margins_from_deltas(d1, d2)
    return Robustness(rho, d1, d2, ugm, lgm, pm, h1, h2, r1.theta_peak_rad, r2.theta_peak_rad)


def robustness(design) -> Robustness:
    """Robustness of a :class:`spider_hil.design.TrackingDesign` (docs/design.md §2).

    An unstable closed loop gives δ1 = δ2 = 0 and zero margins (no guarantee).
    """
    return robustness_from_matrices(design.phi, design.gamma, design.K,
                                    float(design.u_bar[0]))


# --------------------------------------------------------------------------- batched

def _residue_batch(cv, vib):
    """Residues ``M[b, j] = cv[b, :, j] ⊗ vib[b, j, :]`` flattened: (B, n, p·m)."""
    nb, p, n = cv.shape
    m = vib.shape[-1]
    return (np.swapaxes(cv, 1, 2)[:, :, :, None] * vib[:, :, None, :]).reshape(nb, n, p * m)


def _sigma_batch(res, lam, d, theta):
    """σ̄ for a batch of diagonalised systems at per-system frequencies.

    ``G(z) = Σ_j M_j / (z − λ_j) + D``. res (B, n, p·m) from :func:`_residue_batch`,
    lam (B, n), d (B, p, m), theta (B, G) → (B, G).
    """
    nb, p, m = d.shape
    w = 1.0 / (np.exp(1j * theta)[:, :, None] - lam[:, None, :])            # (B, G, n)
    g = (w @ res).reshape(nb, theta.shape[1], p, m) + d[:, None]            # (B, G, p, m)
    gh = np.conj(np.swapaxes(g, -1, -2))
    h = gh @ g if p >= m else g @ gh
    return np.sqrt(np.maximum(np.linalg.eigvalsh(h)[..., -1], 0.0))


def _sigma_exact_batch(a, b, c, d, theta):
    """σ̄ by direct solves, one frequency per system: a (B, n, n), theta (B,) → (B,)."""
    n = a.shape[-1]
    z = np.exp(1j * theta)[:, None, None]
    x = np.linalg.solve(z * np.eye(n) - a, b.astype(complex))
    return np.linalg.svd(c @ x + d, compute_uv=False)[:, 0]


def hinf_norm_batch(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray,
                    rtol: float = 1e-5, theta_hint_rad: np.ndarray | None = None,
                    eig=None, max_iter: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """H∞ norms of a batch of stable discrete systems (vectorised :func:`hinf_norm_detail`).

    Same method and the same certificate (result within ``1 + 2 rtol`` of the true norm):
    sweep, local zoom, then Bruinsma–Steinbuch level-set iterations, each step batched over
    the systems that are not yet certified.

    Parameters
    ----------
    a : ndarray, shape (N, n, n)
    b : ndarray, shape (N, n, m)
    c : ndarray, shape (N, p, n)
    d : ndarray, shape (N, p, m)
    rtol : float
    theta_hint_rad : ndarray, shape (N,), optional
        Extra sweep points (e.g. a neighbouring design's peak).
    eig : tuple of ndarray, optional
        ``np.linalg.eig(a)`` (batched) if already computed.
    max_iter : int
        Cap on level-set iterations; systems still uncertified then go to the scalar path.

    Returns
    -------
    norm : ndarray, shape (N,)
    theta_peak_rad : ndarray, shape (N,)
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c = np.asarray(c, dtype=float)
    d = np.asarray(d, dtype=float)
    nb, n, _ = a.shape
    lam, v = np.linalg.eig(a) if eig is None else eig
    if np.any(np.max(np.abs(lam), axis=1) >= 1.0):
        raise ValueError("hinf_norm_batch needs stable systems (spectral radius < 1)")
    if np.any(np.min(np.abs(lam + 1.0), axis=1) < 1e-9):
        raise np.linalg.LinAlgError("A has an eigenvalue at z = -1; bilinear map undefined")
    ok = np.linalg.cond(v) < 1e8
    norm = np.empty(nb)
    peak = np.empty(nb)
    idx = np.flatnonzero(ok)
    for i in np.flatnonzero(~ok):  # ill-conditioned eigenvectors: the scalar path
        r = hinf_norm_detail(a[i], b[i], c[i], d[i], rtol=rtol)
        norm[i], peak[i] = r.norm, r.theta_peak_rad
    if idx.size == 0:
        return norm, peak
    a, b, c, d, lam, v = a[idx], b[idx], c[idx], d[idx], lam[idx], v[idx]
    res = _residue_batch(c @ v, np.linalg.solve(v, b.astype(complex)))

    def sig(sel, theta):
        return _sigma_batch(res[sel], lam[sel], d[sel], theta)

    def zoom(sel, lo, hi):
        """Batched local maximisation on [lo, hi] per system → (θ, exact σ̄)."""
        rows = np.arange(sel.size)
        for pts in (33, 9, 9, 9, 9):  # 33 first: resolves close double peaks
            t = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, pts)
            s_ = sig(sel, t)
            j = np.argmax(s_, axis=1)
            step = (hi - lo) / (pts - 1)
            best = t[rows, j]
            lo, hi = np.maximum(best - step, 0.0), np.minimum(best + step, math.pi)
        jj = np.clip(j, 1, pts - 2)
        y0, y1, y2 = s_[rows, jj - 1], s_[rows, jj], s_[rows, jj + 1]
        den = y0 - 2.0 * y1 + y2
        with np.errstate(divide="ignore", invalid="ignore"):
            vert = t[rows, jj] + 0.5 * (y0 - y2) / den * (t[:, 1] - t[:, 0])
        use = (j > 0) & (j < pts - 1) & (den < 0) & np.isfinite(vert)
        cand = np.clip(np.where(use, vert, best), 0.0, math.pi)
        v_best = _sigma_exact_batch(a[sel], b[sel], c[sel], d[sel], best)
        v_cand = _sigma_exact_batch(a[sel], b[sel], c[sel], d[sel], cand)
        take = v_cand > v_best
        return np.where(take, cand, best), np.where(take, v_cand, v_best)

    # 1. Sweep: common log grid, each system's pole angles, the hint; then zoom.
    every = np.arange(idx.size)
    base = np.concatenate([[0.0, math.pi], np.geomspace(1e-5, math.pi, 24)])
    cols = [np.broadcast_to(base, (idx.size, base.size)), np.abs(np.angle(lam))]
    if theta_hint_rad is not None:
        cols.append(np.clip(np.asarray(theta_hint_rad, dtype=float)[idx], 0, math.pi)[:, None])
    grid = np.sort(np.concatenate(cols, axis=1), axis=1)
    s0 = sig(every, grid)
    j0 = np.argmax(s0, axis=1)
    th_best, lb = zoom(every, grid[every, np.maximum(j0 - 1, 0)],
                       grid[every, np.minimum(j0 + 1, grid.shape[1] - 1)])

    # 2. Level sets on the bilinear-transformed systems (z = (1 + s)/(1 − s)).
    eye = np.eye(n)
    api = a + eye
    inv_b = np.linalg.solve(api, b)
    c_inv = np.swapaxes(np.linalg.solve(np.swapaxes(api, 1, 2), np.swapaxes(c, 1, 2)), 1, 2)
    ac = np.linalg.solve(api, a - eye)
    bc = math.sqrt(2.0) * inv_b
    cc = math.sqrt(2.0) * c_inv
    dc = d - c @ inv_b
    lb = np.maximum(lb, np.linalg.svd(dc, compute_uv=False)[:, 0])
    m, p = b.shape[-1], c.shape[-2]
    active = every
    for _ in range(max_iter):
        gam = (1.0 + 2.0 * rtol) * lb[active]
        g2 = (gam**2)[:, None, None]
        acs, bcs, ccs, dcs = ac[active], bc[active], cc[active], dc[active]
        dct = np.swapaxes(dcs, 1, 2)
        r = g2 * np.eye(m) - dct @ dcs
        sm = g2 * np.eye(p) - dcs @ dct
        a11 = acs + bcs @ np.linalg.solve(r, dct @ ccs)
        ham = np.concatenate([
            np.concatenate([a11, bcs @ np.linalg.solve(r, np.swapaxes(bcs, 1, 2))], axis=2),
            np.concatenate([-g2 * np.swapaxes(ccs, 1, 2) @ np.linalg.solve(sm, ccs),
                            -np.swapaxes(a11, 1, 2)], axis=2)], axis=1)
        ev = np.linalg.eigvals(ham)
        scale = np.maximum(1.0, np.max(np.abs(ev), axis=1))
        on_axis = (np.abs(ev.real) < 1e-8 * scale[:, None]) & (ev.imag >= 0.0)
        crossing = np.any(on_axis, axis=1)
        if not np.any(crossing):
            active = active[:0]
            break
        # For each uncertified system: the best midpoint between consecutive crossings
        # (or the single crossing), then a zoom between the crossings around it.
        sel, lo_l, hi_l, t0_l = [], [], [], []
        for row in np.flatnonzero(crossing):
            th = np.sort(2.0 * np.arctan(ev[row].imag[on_axis[row]]))
            cand = np.concatenate([th, 0.5 * (th[:-1] + th[1:])]) if th.size > 1 else th
            sc = sig(np.array([active[row]]), cand[None])[0]
            t0 = float(cand[int(np.argmax(sc))])
            below, above = th[th < t0], th[th > t0]
            sel.append(active[row])
            t0_l.append(t0)
            lo_l.append(float(below.max()) if below.size else max(0.0, t0 - 1e-3))
            hi_l.append(float(above.min()) if above.size else min(math.pi, t0 + 1e-3))
        sel_a = np.array(sel)
        t1, v1 = zoom(sel_a, np.array(lo_l), np.array(hi_l))
        better = v1 > lb[sel_a]
        th_best[sel_a[better]] = t1[better]
        lb[sel_a[better]] = v1[better]
        active = sel_a[better]  # no improvement: crossings were roundoff at our level
        if active.size == 0:
            break
    for k in active:  # still uncertified after max_iter: the scalar iteration
        res = hinf_norm_detail(a[k], b[k], c[k], d[k], rtol=rtol,
                               theta_hint_rad=float(th_best[k]), eig=(lam[k], v[k]))
        th_best[k], lb[k] = res.theta_peak_rad, res.norm
    norm[idx], peak[idx] = lb, th_best
    return norm, peak


def robustness_batch(phi: np.ndarray, gamma: np.ndarray, k: np.ndarray,
                     u_scale: float = 1.0) -> dict[str, np.ndarray]:
    """Spectral radius, δ1, δ2 of a batch of loops ``u = −K x`` (vectorised
    :func:`robustness_from_matrices`).

    Parameters
    ----------
    phi : ndarray, shape (N, n, n)
    gamma : ndarray, shape (N, n, m)
    k : ndarray, shape (N, m, n)
    u_scale : float
        Scalar input scaling for conditioning (does not change the norms).

    Returns
    -------
    dict of ndarray, shape (N,)
        ``spectral_radius``, ``delta1``, ``delta2``, ``hinf_h1``, ``hinf_h2``; unstable
        loops get δ1 = δ2 = 0 and NaN norms.
    """
    gv = gamma * u_scale
    kv = k / u_scale
    acl = phi - gv @ kv
    lam, v = np.linalg.eig(acl)
    rho = np.max(np.abs(lam), axis=1)
    nb, m = gv.shape[0], gv.shape[2]
    h1 = np.full(nb, np.nan)
    h2 = np.full(nb, np.nan)
    st = np.flatnonzero(rho < 1.0)
    if st.size:
        e = (lam[st], v[st])
        zero = np.zeros((st.size, m, m))
        eye = np.broadcast_to(np.eye(m), (st.size, m, m))
        h1[st], _ = hinf_norm_batch(acl[st], gv[st], kv[st], zero, eig=e)
        h2[st], _ = hinf_norm_batch(acl[st], gv[st], -kv[st], eye, eig=e)
    with np.errstate(divide="ignore", invalid="ignore"):
        d1 = np.where(rho < 1.0, 1.0 / h1, 0.0)
        d2 = np.where(rho < 1.0, 1.0 / h2, 0.0)
    return {"spectral_radius": rho, "delta1": d1, "delta2": d2, "hinf_h1": h1,
            "hinf_h2": h2}

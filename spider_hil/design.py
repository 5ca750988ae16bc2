"""Digital tracking design (docs/design.md §1): augmented model, ZOH, discrete LQR → K1, K2.

The inputs are ω² in rad²/s² (~3.5e6 at hover), which makes the Riccati equation badly
scaled with the thesis's weights (python-control's default slycot ``dlqr`` fails on them).
We solve the equivalent problem in scaled inputs ``v = u / ū`` (Γ_v = Γ ū, R_v = R ū²) and
map back, K_u = ū K_v: the same optimum.

Accuracy. ``scipy.linalg.solve_discrete_are`` alone is *not* accurate enough on these
weights: on preset ``step-1`` (closed-loop poles within 1.3e-4 of the unit circle) the
scaled solve leaves a relative Riccati residual of 3e-7…2e-6 and its K jumps by 0.05–0.7 %
(Frobenius; a few % in single entries) when Φ changes in its last bits, while the problem is
well conditioned (the refined K moves < 4e-11 under the same perturbations, and the unscaled
balanced solve that ``control.dlqr(method='scipy')`` does lands within 1e-10 of it). We
therefore polish every solution with Newton–Hewer iterations (solve the closed-loop Lyapunov
equation for the cost of the current K, update K), which converge quadratically from any
stabilising K to a residual at roundoff (~1e-16), whatever the starting solver. Newton from
a nearby design's gain (``k_init``, e.g. the neighbouring yaw of a table) skips the DARE.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.linalg

from .airframe import ROLLING_SPIDER, Airframe
from .conventions import (
    C_OUTPUT,
    N_AUG,
    N_INPUTS,
    N_OUTPUTS,
    N_STATES,
    SAMPLE_TIME_S,
    State,
)
from .model import hover_equilibrium, jacobians

__all__ = ["augmented_model", "discretize_zoh", "discretized_at_yaw", "TrackingDesign",
           "design_tracking", "dare_residual", "solve_dlqr_refined", "solve_dare_doubling",
           "RiccatiError", "DesignError", "yaw_rotation",
           "yaw_rotation_aug"]


def augmented_model(yaw_rad: float, af: Airframe = ROLLING_SPIDER
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Continuous augmented model with integrators of the tracked outputs (docs/design.md §1).

    Parameters
    ----------
    yaw_rad : float
        Yaw of the linearisation (rad).
    af : Airframe

    Returns
    -------
    A_aug : ndarray, shape (16, 16)
        ``[[A, 0], [C, 0]]``.
    B_aug : ndarray, shape (16, 4)
        ``[[B], [0]]`` (per rad²/s²).
    """
    a, b = jacobians(yaw_rad, af)
    a_aug = np.zeros((N_AUG, N_AUG))
    a_aug[:N_STATES, :N_STATES] = a
    a_aug[N_STATES:, :N_STATES] = C_OUTPUT
    b_aug = np.zeros((N_AUG, N_INPUTS))
    b_aug[:N_STATES] = b
    return a_aug, b_aug


def discretize_zoh(a: np.ndarray, b: np.ndarray, period_s: float = SAMPLE_TIME_S
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation via the block matrix exponential.

    Parameters
    ----------
    a : ndarray, shape (n, n)
    b : ndarray, shape (n, m)
    period_s : float
        Sample time T (s).

    Returns
    -------
    phi : ndarray, shape (n, n)
        ``exp(A T)``.
    gamma : ndarray, shape (n, m)
        ``∫₀ᵀ exp(A s) ds B``.
    """
    n, m = b.shape
    blk = np.zeros((n + m, n + m))
    blk[:n, :n] = a * period_s
    blk[:n, n:] = b * period_s
    e = scipy.linalg.expm(blk)
    return e[:n, :n], e[:n, n:]


def yaw_rotation(psi_rad: float) -> np.ndarray:
    """``T(ψ)`` on the 12 plant states: rotates the (x, y) and (ẋ, ẏ) pairs by ψ.

    ``A(ψ) = T(ψ) A(0) T(ψ)⁻¹`` and ``B = T(ψ) B`` (docs/model.md §4, docs/design.md §3).

    Parameters
    ----------
    psi_rad : float
        Yaw ψ (rad).

    Returns
    -------
    ndarray, shape (12, 12)
    """
    return _rotation(psi_rad, N_STATES, ((State.X, State.Y), (State.VX, State.VY)))


def yaw_rotation_aug(psi_rad: float) -> np.ndarray:
    """``T(ψ)`` on the 16 augmented states: the (x, y), (ẋ, ẏ) and (∫x, ∫y) pairs.

    Parameters
    ----------
    psi_rad : float
        Yaw ψ (rad).

    Returns
    -------
    ndarray, shape (16, 16)
    """
    return _rotation(psi_rad, N_AUG, ((State.X, State.Y), (State.VX, State.VY),
                                      (N_STATES, N_STATES + 1)))


def _rotation(psi: float, n: int, pairs) -> np.ndarray:
    c, s = math.cos(psi), math.sin(psi)
    t = np.eye(n)
    for i, j in pairs:
        t[i, i], t[i, j], t[j, i], t[j, j] = c, -s, s, c
    return t


@lru_cache(maxsize=32)
def _discretized_yaw0(af: Airframe, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    a, b = augmented_model(0.0, af)
    phi, gamma = discretize_zoh(a, b, period_s)
    phi.setflags(write=False)
    gamma.setflags(write=False)
    return phi, gamma


def discretized_at_yaw(yaw_rad: float, af: Airframe = ROLLING_SPIDER,
                       period_s: float = SAMPLE_TIME_S) -> tuple[np.ndarray, np.ndarray]:
    """ZOH-discretised augmented model ``(Φ(ψ), Γ(ψ))`` at hover with yaw ψ.

    Uses ``A(ψ) = T A(0) T⁻¹``, ``B_aug = T B_aug`` (T = :func:`yaw_rotation_aug`), hence
    ``Φ(ψ) = T Φ(0) T⁻¹`` and ``Γ(ψ) = T Γ(0)`` exactly; the ψ = 0 discretisation is
    computed once per (airframe, T) and cached. Equal to :func:`discretize_zoh` of
    :func:`augmented_model` to roundoff (a test checks 1e-13).

    Returns
    -------
    phi : ndarray, shape (16, 16)
    gamma : ndarray, shape (16, 4)
    """
    phi0, gamma0 = _discretized_yaw0(af, float(period_s))
    t = yaw_rotation_aug(yaw_rad)
    return t @ phi0 @ t.T, t @ gamma0


@dataclass(frozen=True)
class TrackingDesign:
    """One digital LQR tracking design at one yaw.

    Attributes
    ----------
    yaw_rad : float
        Linearisation yaw ψ (rad).
    period_s : float
        Sample time T (s).
    K1 : ndarray, shape (4, 12)
        State-feedback gain (per rad²/s² of input per state unit).
    K2 : ndarray, shape (4, 4)
        Integrator gain.
    x_bar : ndarray, shape (12,)
        Equilibrium state designed at.
    u_bar : ndarray, shape (4,)
        Hover input ω² (rad²/s²).
    phi : ndarray, shape (16, 16)
        Discrete augmented Φ.
    gamma : ndarray, shape (16, 4)
        Discrete augmented Γ (per rad²/s²).
    Q : ndarray, shape (16, 16)
    R : ndarray, shape (4, 4)
    dare_residual : float
        Relative residual of the discrete Riccati equation at the returned gain (scaled
        inputs; see :func:`dare_residual`).
    newton_steps : int
        Newton–Hewer refinement steps taken.
    """

    yaw_rad: float
    period_s: float
    K1: np.ndarray
    K2: np.ndarray
    x_bar: np.ndarray
    u_bar: np.ndarray
    phi: np.ndarray
    gamma: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    dare_residual: float = float("nan")
    newton_steps: int = 0

    @property
    def K(self) -> np.ndarray:
        """Augmented gain ``[K1 | K2]`` (4×16) of the design model.

        In design coordinates ``u − ū = −K [x − x̄; ξ]`` where ``ξ`` integrates ``y − r``;
        the thesis's integrator ``xa`` integrates ``r − y = −ξ``, hence its ``+ K2 xa``.
        """
        return np.hstack([self.K1, self.K2])

    @property
    def phi_cl(self) -> np.ndarray:
        """Closed-loop ``Φ − Γ K`` (16×16)."""
        return self.phi - self.gamma @ self.K

    @property
    def spectral_radius(self) -> float:
        """Largest closed-loop eigenvalue magnitude (< 1 means stable)."""
        return float(np.max(np.abs(np.linalg.eigvals(self.phi_cl))))


def _as_matrix(w, n: int, name: str) -> np.ndarray:
    w = np.asarray(w, dtype=float)
    if w.ndim == 1:
        if w.shape != (n,):
            raise ValueError(f"{name} diagonal must have {n} entries, got {w.shape[0]}")
        w = np.diag(w)
    if w.shape != (n, n):
        raise ValueError(f"{name} must be {n}x{n}, got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ValueError(f"{name} has NaN or infinite entries")
    if not np.allclose(w, w.T):
        raise ValueError(f"{name} must be symmetric")
    return w


def design_tracking(yaw_rad: float, Q, R, af: Airframe = ROLLING_SPIDER,
                    period_s: float = SAMPLE_TIME_S,
                    position_ned_m=(2.0, 2.0, -2.0), *,
                    k_init: np.ndarray | None = None) -> TrackingDesign:
    """Digital LQR tracking design at hover with yaw ψ (docs/design.md §1).

    Parameters
    ----------
    yaw_rad : float
        Linearisation yaw ψ (rad).
    Q : array_like, shape (16,) or (16, 16)
        State weight (diagonal or full), augmented-state order (12 states then 4
        integrators of ``[x, y, z, ψ]``).
    R : array_like, shape (4,) or (4, 4)
        Input weight (per (rad²/s²)²).
    af : Airframe
    period_s : float
        Sample time T (s).
    position_ned_m : sequence of 3 float
        Position of the equilibrium x̄ (m, NED); the thesis uses (2, 2, −2).
    k_init : ndarray, shape (4, 16), optional
        A nearby stabilising gain ``[K1 | K2]`` (rad²/s² units) to start the Newton
        iteration from instead of solving the DARE (same result, faster).

    Returns
    -------
    TrackingDesign
    """
    q = _as_matrix(Q, N_AUG, "Q")
    r = _as_matrix(R, N_INPUTS, "R")
    if not period_s > 0:
        raise ValueError("period_s must be > 0")
    phi, gamma = discretized_at_yaw(yaw_rad, af, period_s)
    x_bar, u_bar = hover_equilibrium(yaw_rad, position_ned_m, af)
    scale = float(u_bar[0])
    k0 = None if k_init is None else np.asarray(k_init, dtype=float) / scale
    try:
        k_v, _p, res, steps = solve_dlqr_refined(phi, gamma * scale, q, r * scale**2, k0)
    except RiccatiError as exc:
        raise DesignError(float(yaw_rad), q, r, exc) from exc
    k = k_v * scale
    k1 = k[:, :N_STATES].copy()
    k2 = k[:, N_STATES:].copy()
    assert k2.shape == (N_INPUTS, N_OUTPUTS)
    return TrackingDesign(float(yaw_rad), float(period_s), k1, k2, x_bar, u_bar, phi, gamma,
                          q, r, res, steps)


class RiccatiError(np.linalg.LinAlgError):
    """No stabilising LQR gain: every start of the chain failed.

    Attributes
    ----------
    attempts : tuple of (str, str)
        ``(start, why it failed)`` for every start tried, in order.
    residual : float
        Best relative Riccati residual reached (``nan`` when no start gave one).
    """

    def __init__(self, message: str, attempts: tuple[tuple[str, str], ...] = (),
                 residual: float = float("nan")):
        super().__init__(message)
        self.attempts = attempts
        self.residual = residual


class DesignError(ValueError):
    """A tracking design that has no stabilising LQR solution, named by its weights.

    Attributes
    ----------
    yaw_rad : float
    q_diag, r_diag : tuple of float
        Diagonals of Q and R (full matrices: their diagonals; ``full`` says so).
    residual : float
        Best Riccati residual reached (``nan`` when none).
    attempts : tuple of (str, str)
        The solver chain's starts and why each failed.
    """

    def __init__(self, yaw_rad: float, q: np.ndarray, r: np.ndarray, cause: RiccatiError):
        self.yaw_rad = yaw_rad
        self.q_diag = tuple(float(v) for v in np.diag(q))
        self.r_diag = tuple(float(v) for v in np.diag(r))
        self.full = bool(np.count_nonzero(q - np.diag(np.diag(q)))
                         or np.count_nonzero(r - np.diag(np.diag(r))))
        self.residual = cause.residual
        self.attempts = cause.attempts
        fmt = ", ".join
        res = ("no Riccati residual reached" if not math.isfinite(self.residual)
               else f"best Riccati residual {self.residual:.1e}")
        super().__init__(
            f"no stabilising LQR gain at ψ = {yaw_rad:.6g} rad for Q diag "
            f"[{fmt(f'{v:g}' for v in self.q_diag)}], R diag "
            f"[{fmt(f'{v:g}' for v in self.r_diag)}]{' (full matrices)' if self.full else ''}"
            f" — {res}. Every tracked output needs a positive integrator weight (Q[12:16]) "
            f"and R must be positive definite; tried: "
            + "; ".join(f"{n}: {w}" for n, w in self.attempts))


def _gain_from_p(phi, gamma, r, p):
    return np.linalg.solve(r + gamma.T @ p @ gamma, gamma.T @ p @ phi)


def dare_residual(phi: np.ndarray, gamma: np.ndarray, q: np.ndarray, r: np.ndarray,
                  p: np.ndarray) -> float:
    """Relative residual of the discrete algebraic Riccati equation.

    ``‖Φᵀ P Φ − P − Φᵀ P Γ (R + Γᵀ P Γ)⁻¹ Γᵀ P Φ + Q‖_F / max(‖P‖_F, ‖Q‖_F)``.

    Parameters
    ----------
    phi : ndarray, shape (n, n)
    gamma : ndarray, shape (n, m)
    q : ndarray, shape (n, n)
    r : ndarray, shape (m, m)
    p : ndarray, shape (n, n)

    Returns
    -------
    float
    """
    pg = p @ gamma
    res = phi.T @ p @ phi - p - phi.T @ pg @ np.linalg.solve(r + gamma.T @ pg, pg.T @ phi) + q
    return float(np.linalg.norm(res) / max(np.linalg.norm(p), np.linalg.norm(q), 1e-300))


def solve_dare_doubling(phi: np.ndarray, gamma: np.ndarray, q: np.ndarray, r: np.ndarray,
                        rtol: float = 1e-14, max_iter: int = 64) -> tuple[np.ndarray, int]:
    """Stabilising DARE solution by the structure-preserving doubling algorithm (SDA).

    Solves ``P = Φᵀ P Φ − Φᵀ P Γ (R + Γᵀ P Γ)⁻¹ Γᵀ P Φ + Q`` with ``A₀ = Φ``,
    ``G₀ = Γ R⁻¹ Γᵀ``, ``H₀ = Q`` and, with ``W = I + Gₖ Hₖ``,
    ``Aₖ₊₁ = Aₖ W⁻¹ Aₖ``, ``Gₖ₊₁ = Gₖ + Aₖ W⁻¹ Gₖ Aₖᵀ``, ``Hₖ₊₁ = Hₖ + Aₖᵀ Hₖ W⁻¹ Aₖ``
    (Chu, Fan & Lin 2005); ``Hₖ → P`` quadratically, the error falling like ``ρ^(2^k)``
    with ρ the closed-loop spectral radius (18 steps for ρ = 1 − 1.3e-4, preset step-1).
    Only linear solves and products: no QZ reordering, whose success depends on the BLAS
    kernel (docs/platform-notes.md, "OpenBLAS kernels"), so every CPU takes the same path.

    Parameters
    ----------
    phi : ndarray, shape (n, n)
    gamma : ndarray, shape (n, m)
    q : ndarray, shape (n, n)
        Symmetric positive semidefinite.
    r : ndarray, shape (m, m)
        Symmetric positive definite.
    rtol : float
        Stop when ``H`` changes by less than this (relative, Frobenius).
    max_iter : int

    Returns
    -------
    P : ndarray, shape (n, n)
    iterations : int

    Raises
    ------
    numpy.linalg.LinAlgError
        When ``I + G H`` is singular, the iterates stop being finite, or the doubling does
        not converge in ``max_iter`` steps (closed-loop poles on the unit circle).
    """
    n = phi.shape[0]
    a = np.array(phi, dtype=float)
    g = gamma @ np.linalg.solve(r, gamma.T)
    g = 0.5 * (g + g.T)
    h = np.array(q, dtype=float)
    eye = np.eye(n)
    for it in range(1, max_iter + 1):
        w = eye + g @ h
        wa = np.linalg.solve(w, a)
        wg = np.linalg.solve(w, g)
        h_new = h + a.T @ h @ wa
        g = g + a @ wg @ a.T
        a = a @ wa
        h_new = 0.5 * (h_new + h_new.T)
        g = 0.5 * (g + g.T)
        if not (np.all(np.isfinite(h_new)) and np.all(np.isfinite(a))):
            raise np.linalg.LinAlgError("doubling iterates are not finite")
        change = np.linalg.norm(h_new - h) / max(np.linalg.norm(h_new), 1e-300)
        h = h_new
        if change < rtol:
            return h, it
    raise np.linalg.LinAlgError(f"doubling did not converge in {max_iter} steps "
                                f"(last relative change {change:.1e})")


def _spectral_radius(m: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(m))))


def _start_gains(phi, gamma, q, r, k_init):
    """Candidate starting gains for Newton, most trusted first: (name, thunk)."""
    if k_init is not None:
        yield "k_init", lambda: np.asarray(k_init, dtype=float)
    yield "doubling", lambda: _gain_from_p(phi, gamma, r,
                                           solve_dare_doubling(phi, gamma, q, r)[0])
    yield "scipy-dare", lambda: _gain_from_p(phi, gamma, r,
                                             scipy.linalg.solve_discrete_are(phi, gamma, q, r))
    yield "scipy-dare-unbalanced", lambda: _gain_from_p(
        phi, gamma, r, scipy.linalg.solve_discrete_are(phi, gamma, q, r, balanced=False))


def _newton_hewer(phi, gamma, q, r, k, rtol, max_newton):
    """Newton–Hewer from a stabilising ``k``: returns (K, P, steps)."""
    p = None
    prev = math.inf
    steps = 0
    for steps in range(1, max_newton + 1):  # noqa: B007 (steps is returned)
        acl = phi - gamma @ k
        p = scipy.linalg.solve_discrete_lyapunov(acl.T, q + k.T @ r @ k)
        p = 0.5 * (p + p.T)
        k_new = _gain_from_p(phi, gamma, r, p)
        change = np.linalg.norm(k_new - k) / max(np.linalg.norm(k_new), 1e-300)
        k = k_new
        # Converged, or at the roundoff floor: quadratic convergence has stopped
        # (the change no longer halves) below 1e-10, where K is as good as it gets.
        if change < rtol or (change < 1e-10 and change > 0.5 * prev):
            break
        prev = change
    return k, p, steps


def solve_dlqr_refined(phi: np.ndarray, gamma: np.ndarray, q: np.ndarray, r: np.ndarray,
                       k_init: np.ndarray | None = None, rtol: float = 1e-13,
                       max_newton: int = 12) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Discrete LQR gain, polished by Newton–Hewer iterations to roundoff.

    A chain of starts, each tried until one gives a stabilising gain whose Newton polish
    reaches a Riccati residual below 1e-10: ``k_init`` (when given), the structure-
    preserving doubling algorithm (:func:`solve_dare_doubling`, no QZ reordering: the same
    path on every BLAS kernel), then ``scipy.linalg.solve_discrete_are`` balanced and
    unbalanced. Each Newton step solves ``P = Φ_clᵀ P Φ_cl + Q + Kᵀ R K`` for the current
    ``K`` and sets ``K = (R + Γᵀ P Γ)⁻¹ Γᵀ P Φ``; it stops when ``K`` changes by less than
    ``rtol`` (relative, Frobenius) or stagnates at the roundoff floor.

    Parameters
    ----------
    phi : ndarray, shape (n, n)
    gamma : ndarray, shape (n, m)
    q : ndarray, shape (n, n)
    r : ndarray, shape (m, m)
    k_init : ndarray, shape (m, n), optional
    rtol : float
    max_newton : int

    Returns
    -------
    K : ndarray, shape (m, n)
    P : ndarray, shape (n, n)
    residual : float
        :func:`dare_residual` at ``P``.
    steps : int
        Newton steps taken.

    Raises
    ------
    RiccatiError
        When no start gives a stabilising solution; it lists every start and why it
        failed, and the best residual reached.
    """
    attempts: list[tuple[str, str]] = []
    best_res = math.inf
    for name, start in _start_gains(phi, gamma, q, r, k_init):
        try:
            with np.errstate(all="ignore"):
                k0 = start()
            if not np.all(np.isfinite(k0)):
                attempts.append((name, "gain not finite"))
                continue
            rho0 = _spectral_radius(phi - gamma @ k0)
            if not rho0 < 1.0:
                attempts.append((name, f"not stabilising (spectral radius {rho0:.6g})"))
                continue
            k, p, steps = _newton_hewer(phi, gamma, q, r, k0, rtol, max_newton)
            if not (np.all(np.isfinite(k)) and np.all(np.isfinite(p))):
                attempts.append((name, "Newton refinement not finite"))
                continue
            rho = _spectral_radius(phi - gamma @ k)
            res = dare_residual(phi, gamma, q, r, p)
            best_res = min(best_res, res)
            if not rho < 1.0:
                attempts.append((name, f"refined gain not stabilising (ρ = {rho:.6g})"))
                continue
            if not res < 1e-10:
                attempts.append((name, f"residual {res:.1e} after {steps} Newton steps"))
                continue
            return k, p, res, steps
        except (np.linalg.LinAlgError, ValueError) as exc:
            attempts.append((name, f"{type(exc).__name__}: {exc}"))
    why = "; ".join(f"{n}: {w}" for n, w in attempts)
    res_txt = "no residual" if not math.isfinite(best_res) else f"best residual {best_res:.1e}"
    raise RiccatiError(f"no stabilising LQR gain ({res_txt}; tried {why})",
                       tuple(attempts), best_res if math.isfinite(best_res) else math.nan)

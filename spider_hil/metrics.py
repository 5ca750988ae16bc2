"""Tracking metrics of a closed-loop run (the ``sim`` verb and the service's ``fly`` summary).

The position-error statistics are computed in one place, :func:`position_error_stats`, for
both: :func:`tracking_metrics` (a simulated run or a flight log) and the ``fly`` verb's
summary of telemetry samples (``bridge.tools.cli.tracking_summary``).

:func:`tracking_metrics` takes anything with arrays ``t`` (n,), ``x`` (n, 12), ``u`` (n, 4),
``ref`` (n, 11) (a :class:`spider_hil.sim.SimResult`, or a flight log) and returns a plain,
JSON-ready dict. Errors are ``y − r`` (yaw: the shortest angle). For periodic paths the
error statistics skip the first loop (the thesis's convention: the vehicle starts away from
the reference and catches up); tilt, rotor speeds and saturation cover the whole run.
"""

from __future__ import annotations

import math

import numpy as np

from .conventions import Ref, State

__all__ = ["tracking_metrics", "position_error_stats", "first_loop_s", "step_response"]

_AXES = ("x", "y", "z", "yaw")


def nearest_rank(values, q: float) -> float | None:
    """The ``q``-quantile of ``values`` by the nearest-rank rule (no interpolation).

    The smallest value with at least ``ceil(q * n)`` of the ``n`` values at or below it: a
    95th percentile of 20 samples is the 19th smallest, so one outlier in 20 does not set
    it, as a p95 must not; of fewer than 20 it is their largest.

    Parameters
    ----------
    values : iterable of float, length n
        The samples (any unit; the result has it).
    q : float
        The quantile, 0 < q <= 1.

    Returns
    -------
    float or None
        The quantile; None when ``values`` is empty.
    """
    s = sorted(values)
    if not s:
        return None
    return s[max(0, math.ceil(q * len(s) - 1e-9) - 1)]  # 1e-9: 0.95 * 20 is 19, not 19+


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def position_error_stats(e_ned_m) -> dict:
    """Statistics of position errors: the one place they are computed.

    Parameters
    ----------
    e_ned_m : array_like, shape (n, 3), n ≥ 1
        Position errors ``y − r`` (m, NED), one row per sample.

    Returns
    -------
    dict
        ``rms_m``, ``max_m`` (the 3-D error's norm), ``rms_xy_m``, ``max_xy_m``
        (horizontal), ``rms_{x,y,z}_m``, ``max_{x,y,z}_m`` (absolute, per axis) and
        ``final_m`` (the last sample's 3-D error), all in m.
    """
    e = np.asarray(e_ned_m, dtype=float).reshape(-1, 3)
    if e.shape[0] == 0:
        raise ValueError("no samples")
    exy = np.hypot(e[:, 0], e[:, 1])
    e3 = np.sqrt(np.square(e).sum(axis=1))
    return {
        "rms_m": _rms(e3),
        "max_m": float(np.max(e3)),
        "rms_xy_m": _rms(exy),
        "max_xy_m": float(np.max(exy)),
        "rms_x_m": _rms(e[:, 0]),
        "rms_y_m": _rms(e[:, 1]),
        "rms_z_m": _rms(e[:, 2]),
        "max_x_m": float(np.max(np.abs(e[:, 0]))),
        "max_y_m": float(np.max(np.abs(e[:, 1]))),
        "max_z_m": float(np.max(np.abs(e[:, 2]))),
        "final_m": float(e3[-1]),
    }


def first_loop_s(trajectory) -> float:
    """Time the error statistics skip for ``trajectory``: one loop for periodic paths.

    Figure-8 and lemniscate: 2π·Tp; helix: π·Tp; a :class:`~spider_hil.trajectories.Chain`
    adds the start of its last piece (e.g. a joining segment); a shifted trajectory its
    shift; anything else 0.
    """
    if trajectory is None:
        return 0.0
    kind = getattr(trajectory, "kind", None)
    if kind in ("figure8", "lemniscate"):
        return 2.0 * math.pi * trajectory.period_s
    if kind == "helix":
        return math.pi * trajectory.period_s
    if kind == "shifted":
        return trajectory.t0_s + first_loop_s(trajectory.traj)
    if kind == "chain":
        return trajectory._starts[-1] + first_loop_s(trajectory.parts[-1])
    return 0.0


def step_response(t: np.ndarray, y: np.ndarray, target: float, band_rel: float = 0.02,
                  band_abs: float = 0.01) -> tuple[float | None, float]:
    """Settling time and overshoot of one axis' response to a constant target.

    Parameters
    ----------
    t : ndarray, shape (n,)
        Time (s).
    y : ndarray, shape (n,)
        Response.
    target : float
        Constant reference.
    band_rel, band_abs : float
        Settled means ``|y − target| ≤ max(band_rel·|target − y[0]|, band_abs)`` from then on.

    Returns
    -------
    settling_s : float or None
        Time after which the response stays in the band (``None`` if it ends outside).
    overshoot_pct : float
        Largest excursion beyond the target, in % of the step (0 for a zero step).
    """
    err = y - target
    step = target - y[0]
    band = max(band_rel * abs(step), band_abs)
    outside = np.nonzero(np.abs(err) > band)[0]
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == len(y) - 1:
        settling = None
    else:
        settling = float(t[outside[-1] + 1] - t[0])
    if abs(step) < 1e-12:
        overshoot = 0.0
    else:
        overshoot = float(max(0.0, np.max(err * math.copysign(1.0, step))) / abs(step) * 100.0)
    return settling, overshoot


def tracking_metrics(result, *, skip_s: float | None = None, omega_max_radps: float | None = None,
                     step: bool | None = None) -> dict:
    """Tracking metrics of a run.

    Parameters
    ----------
    result : SimResult or similar
        Needs ``t`` (n,), ``x`` (n, 12), ``u`` (n, 4) ω², ``ref`` (n, 11); optional
        ``trajectory`` (to find the first loop) and ``airframe`` (for ω_max).
    skip_s : float, optional
        Start of the error window (s); default :func:`first_loop_s` of the trajectory
        (capped so at least the last quarter of the run is kept).
    omega_max_radps : float, optional
        Rotor limit for the saturation time; default the result's airframe's.
    step : bool, optional
        Whether to report settling time/overshoot; default: when the reference is constant.

    Returns
    -------
    dict
        ``rms_xy_m``, ``max_xy_m``, ``rms_{x,y,z}_m``, ``max_{x,y,z}_m`` (absolute),
        ``rms_yaw_rad``, ``max_yaw_rad``, ``max_tilt_rad``, ``max_roll_rad``,
        ``max_pitch_rad``, ``omega_min_radps``, ``omega_max_radps``, ``saturation_s``,
        ``window_s`` ([start, end] of the error window), ``duration_s``, ``finite``;
        for steps also ``settling_s`` and ``overshoot_pct`` (dicts over x, y, z, yaw;
        a ``None`` settling time means not settled by the end).
    """
    t = np.asarray(result.t, dtype=float)
    x = np.asarray(result.x, dtype=float)
    u = np.asarray(result.u, dtype=float)
    ref = np.asarray(result.ref, dtype=float)
    if t.ndim != 1 or x.shape != (t.size, 12) or u.shape != (t.size, 4) or \
            ref.shape != (t.size, 11):
        raise ValueError("result needs t (n,), x (n, 12), u (n, 4), ref (n, 11)")
    if t.size == 0:
        raise ValueError("empty result")
    traj = getattr(result, "trajectory", None)
    if skip_s is None:
        skip_s = first_loop_s(traj)
        t_end = float(t[-1])
        skip_s = min(skip_s, t[0] + 0.75 * (t_end - t[0]))
    win = t >= t[0] + skip_s if skip_s > 0 else np.ones(t.size, dtype=bool)
    if not np.any(win):
        win[-1] = True
    e = x[:, [State.X, State.Y, State.Z]] - ref[:, [Ref.X, Ref.Y, Ref.Z]]
    e_yaw = np.mod(x[:, State.YAW] - ref[:, Ref.YAW] + np.pi, 2 * np.pi) - np.pi
    ew, eyw = e[win], e_yaw[win]
    pos = position_error_stats(ew)
    finite = bool(np.all(np.isfinite(x)) and np.all(np.isfinite(u)))
    tilt = np.arccos(np.clip(np.cos(x[:, State.ROLL]) * np.cos(x[:, State.PITCH]), -1.0, 1.0))
    if omega_max_radps is None:
        af = getattr(result, "airframe", None)
        omega_max_radps = af.omega_max_radps if af is not None else math.inf
    omega = np.sqrt(np.maximum(u, 0.0))
    at_limit = np.any((u <= 0.0) | (omega >= omega_max_radps * (1.0 - 1e-9)), axis=1)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    out = {
        **{k: pos[k] for k in ("rms_xy_m", "max_xy_m", "rms_x_m", "rms_y_m", "rms_z_m",
                               "max_x_m", "max_y_m", "max_z_m")},
        "rms_yaw_rad": _rms(eyw),
        "max_yaw_rad": float(np.max(np.abs(eyw))),
        "max_tilt_rad": float(np.max(tilt)),
        "max_roll_rad": float(np.max(np.abs(x[:, State.ROLL]))),
        "max_pitch_rad": float(np.max(np.abs(x[:, State.PITCH]))),
        "omega_min_radps": float(np.min(omega)),
        "omega_max_radps": float(np.max(omega)),
        "saturation_s": float(np.count_nonzero(at_limit) * dt),
        "window_s": [float(t[win][0]), float(t[-1])],
        "duration_s": float(t[-1] - t[0] + dt),
        "finite": finite,
    }
    if step is None:
        step = bool(np.all(np.ptp(ref, axis=0) < 1e-12))
    if step:
        settle, over = {}, {}
        ys = (x[:, State.X], x[:, State.Y], x[:, State.Z],
              ref[0, Ref.YAW] + e_yaw)  # yaw relative to the target, shortest angle
        targets = ref[-1, [Ref.X, Ref.Y, Ref.Z, Ref.YAW]]
        for name, y, tgt in zip(_AXES, ys, targets, strict=True):
            settle[name], over[name] = step_response(t, y, float(tgt))
        out["settling_s"] = settle
        out["overshoot_pct"] = over
    return out

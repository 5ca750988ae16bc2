"""The thesis's runs as named scenarios (``spider-hil sim --scenario NAME``).

=====================  ===========================================================  ======
name                   what                                                         form
=====================  ===========================================================  ======
step-1 … step-4        fixed-gain design of that preset (at (2, 2, −2, π/6)); start  thesis
                       at rest on the ground at the origin, r = (2, 2, −2, π/6),
                       60 s (step-1: 200 s)
figure8-pi3 … -exact   figure-8 (Ax = Ay = 2 m, Tp = 10 s, 140 s) on the table of    ff
                       that Δ (``gains/sched-<Δ>-vel.npz``; ``exact-vel.npz``),
                       starting hovering 1 m off the reference start
helix                  helix (15 m, 0.5 m/s climb, 70 s), starting 1 m off and      ff
                       0.5 m below the reference start
lemniscate             lemniscate (2 m, 0.5 m/s climb, 70 s), starting 1 m off      ff
=====================  ===========================================================  ======

Any scenario flies in the other form with ``--form`` (e.g. ``--scenario figure8-pi3 --form
thesis``: the integrators alone follow the path, ~0.6–0.7 m RMS). Gains come from the shipped
tables when present (:func:`load_schedule`), otherwise the same
schedule is designed in memory (slower start, same numbers).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .airframe import ROLLING_SPIDER
from .conventions import SAMPLE_TIME_S
from .design import design_tracking
from .gains import tables_dir
from .presets import get_preset
from .schedule import GainSchedule
from .sim import SimResult, design_schedule, initial_state, simulate
from .trajectories import Figure8, Helix, Lemniscate, Step

__all__ = [
    "Scenario",
    "SCENARIOS",
    "TABLES",
    "DEFAULT_TABLE",
    "GAINS_DIR",
    "get_scenario",
    "load_schedule",
    "fixed_schedule",
    "run_scenario",
]

#: The shipped tables' folder (package data: gains/__init__.py).
GAINS_DIR = tables_dir()
#: The default gain table of ``spider-hil sim`` and the service.
DEFAULT_TABLE = "sched-1deg-vel"
#: Shipped table names → (design preset, grid points or None for the exact schedule).
TABLES: dict[str, tuple[str, int | None]] = {}
for _suffix, _preset in (("", "schedule"), ("-vel", "schedule-penalties")):
    for _tag, _n in (("pi3", 6), ("pi12", 24), ("pi30", 60), ("1deg", 360)):
        TABLES[f"sched-{_tag}{_suffix}"] = (_preset, _n)
    TABLES[f"exact{_suffix}"] = (_preset, None)


@functools.lru_cache(maxsize=16)
def _load_cached(key: str) -> GainSchedule:
    path = Path(key)
    if path.suffix == ".npz" or path.exists():
        from .gaintable import load_table

        return load_table(path)
    name = key
    shipped = GAINS_DIR / f"{name}.npz"
    if shipped.exists():
        from .gaintable import load_table

        return load_table(shipped)
    if name not in TABLES:
        raise ValueError(f"unknown gain table {name!r}; shipped: {', '.join(TABLES)}")
    preset, n = TABLES[name]
    return design_schedule(preset, n_points=n)


def load_schedule(name_or_path: str) -> GainSchedule:
    """A gain schedule by shipped table name (``sched-pi3-vel`` …) or by file path.

    Parameters
    ----------
    name_or_path : str
        A path to a ``.npz`` table, or a name in :data:`TABLES` (loaded from ``gains/``,
        designed in memory if the file is absent).

    Returns
    -------
    GainSchedule
        Cached per name.

    Raises
    ------
    ValueError
        Unknown name; :class:`spider_hil.gaintable.GainTableError` for a bad file.
    """
    return _load_cached(str(name_or_path))


@functools.lru_cache(maxsize=8)
def fixed_schedule(preset: str) -> GainSchedule:
    """A constant-gain "schedule" holding one preset design (the thesis's step runs).

    A one-point grid: ``K(s) = K(ψ_design)`` for every s, x̄ the design's equilibrium.
    """
    p = get_preset(preset)
    d = design_tracking(p.yaw_rad, p.Q, p.R, ROLLING_SPIDER, SAMPLE_TIME_S, p.position_ned_m)
    return GainSchedule(kind="grid", psi_grid_rad=np.zeros(1), K1=d.K1[None], K2=d.K2[None],
                        x_bar=d.x_bar[None], u_bar=d.u_bar, period_s=SAMPLE_TIME_S,
                        airframe=ROLLING_SPIDER, scheduling="measured_yaw",
                        spectral_radius=np.array([d.spectral_radius]), table_id=preset)


@dataclass(frozen=True)
class Scenario:
    """A named run and the envelope it must stay in.

    Attributes
    ----------
    name, description : str
    trajectory : trajectory
    duration_s : float
    gains : str
        Table name (:data:`TABLES`) or ``"preset:<name>"`` for a fixed design.
    form : str
    start_pose : tuple of 4 float
        Initial pose, at rest (m, rad).
    max_tilt_rad, max_rms_xy_m, max_final_err_m : float
        The sane envelope: tilt over the run, xy RMS error (after the first loop), and
        the final 3-D position error.
    """

    name: str
    description: str
    trajectory: object
    duration_s: float
    gains: str
    form: str
    start_pose: tuple
    max_tilt_rad: float = 0.7
    max_rms_xy_m: float = 0.1
    max_final_err_m: float = 0.1
    extra: dict = field(default_factory=dict)

    def schedule(self) -> GainSchedule:
        """The scenario's gains."""
        if self.gains.startswith("preset:"):
            return fixed_schedule(self.gains.split(":", 1)[1])
        return load_schedule(self.gains)

    def check(self, metrics: dict, result: SimResult) -> list[str]:
        """Envelope violations (empty list: the run was sane)."""
        bad = []
        if not metrics["finite"]:
            bad.append("state became NaN/inf")
        if metrics["max_tilt_rad"] > self.max_tilt_rad:
            bad.append(f"tilt {metrics['max_tilt_rad']:.3f} rad > {self.max_tilt_rad}")
        if metrics["rms_xy_m"] > self.max_rms_xy_m:
            bad.append(f"xy RMS {metrics['rms_xy_m']:.3f} m > {self.max_rms_xy_m}")
        err = float(np.linalg.norm(result.x_final[:3] - result.ref[-1, :3]))
        if err > self.max_final_err_m:
            bad.append(f"final position error {err:.3f} m > {self.max_final_err_m}")
        return bad


def _build() -> dict[str, Scenario]:
    out: dict[str, Scenario] = {}
    target = Step(x_m=2.0, y_m=2.0, z_m=-2.0, yaw_rad=math.pi / 6)
    for i in range(1, 5):
        dur = 200.0 if i == 1 else 60.0
        out[f"step-{i}"] = Scenario(
            f"step-{i}", f"thesis step: preset step-{i}, origin at rest → (2, 2, −2, π/6)",
            target, dur, f"preset:step-{i}", "thesis", (0.0, 0.0, 0.0, 0.0),
            max_tilt_rad=0.7, max_rms_xy_m=1.5, max_final_err_m=0.05)
    f8 = Figure8()
    s0 = f8.start_pose()
    off = (s0[0] - 0.7, s0[1] + 0.7, s0[2], s0[3])  # 1 m off the reference start
    for tag in ("pi3", "pi12", "pi30", "1deg", "exact"):
        table = f"sched-{tag}-vel" if tag != "exact" else "exact-vel"
        out[f"figure8-{tag}"] = Scenario(
            f"figure8-{tag}", f"figure-8, 140 s, table {table}, feedforward form", f8, 140.0,
            table, "feedforward", off, max_rms_xy_m=0.03, max_final_err_m=0.05)
    hx = Helix()
    h0 = hx.start_pose()
    out["helix"] = Scenario(
        "helix", "helix 15 m, climbing 0.5 m/s, 70 s; starts 1 m off, 0.5 m low", hx, 70.0,
        DEFAULT_TABLE, "feedforward", (h0[0] - 0.7, h0[1] - 0.7, h0[2] + 0.5, h0[3]),
        max_tilt_rad=0.9, max_rms_xy_m=0.05, max_final_err_m=0.1)
    lm = Lemniscate()
    l0 = lm.start_pose()
    out["lemniscate"] = Scenario(
        "lemniscate", "lemniscate 2 m, climbing 0.5 m/s, 70 s; starts 1 m off", lm, 70.0,
        DEFAULT_TABLE, "feedforward", (l0[0] - 0.7, l0[1] + 0.7, l0[2] + 0.3, l0[3]),
        max_rms_xy_m=0.03, max_final_err_m=0.1)
    return out


#: All named scenarios.
SCENARIOS: dict[str, Scenario] = _build()


def get_scenario(name: str) -> Scenario:
    """A scenario by name, with an error listing the known ones."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}") from None


def run_scenario(name: str, *, form: str | None = None, schedule: GainSchedule | None = None,
                 duration_s: float | None = None, scheduling: str | None = None) -> SimResult:
    """Fly a scenario (the single-vehicle fast path).

    Parameters
    ----------
    name : str
    form, schedule, duration_s, scheduling : optional overrides

    Returns
    -------
    SimResult
    """
    sc = get_scenario(name)
    return simulate(schedule or sc.schedule(), sc.trajectory, duration_s or sc.duration_s,
                    x0=initial_state(sc.start_pose), form=form or sc.form,
                    scheduling=scheduling)

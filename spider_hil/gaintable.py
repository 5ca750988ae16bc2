"""Gain tables (docs/gain-tables.md; the schedule: docs/design.md §3): TOML specs, building,
and validated table files.

A *spec* (:class:`TableSpec`, a TOML file in ``gains/``) says what to design; a *table*
(``.npz``, loaded with ``allow_pickle=False``) holds the designs. :func:`load_table` checks
everything before it hands a :class:`~spider_hil.schedule.GainSchedule` to a controller and
refuses with a :class:`GainTableError` naming the problem.

Table file, format version 1 (an uncompressed ``.npz`` with fixed zip timestamps, so a rebuild
of the same spec on the same machine is byte-identical)::

    format_version   int64 ()            1
    kind             str ()              "grid" | "equivariant"
    psi_grid_rad     float64 (N,)        i Δ (grid) or [0] (equivariant)
    K1               float64 (N, 4, 12)  thesis sign: u = ū − K1 (x − x̄) + K2 xa
    K2               float64 (N, 4, 4)
    x_bar            float64 (N, 12)     (0, 0, −h, 0, 0, ψ_i, 0 …)
    u_bar            float64 (4,)        hover ω² (rad²/s²)
    period_s         float64 ()
    spectral_radius  float64 (N,)        closed loop at each grid point
    spectral_radius_mid float64 (N,)     closed loop at each midpoint, interpolated gains
    delta1, delta2   float64 (N,)        1/‖H1‖∞, 1/‖H2‖∞ per grid point (docs/design.md §2)
    spec_json        str ()              the TableSpec
    airframe_json    str ()              Airframe.fingerprint(), sorted keys
    sha256           str ()              over all of the above (see :func:`contents_sha256`)

Why x̄ sits on the z-axis, ``(0, 0, −h)``: the position part of x̄ enters the thesis control
law through ``K1 (x − x̄)``; a point on the yaw axis is invariant under the yaw rotation
``T(ψ)``, so the equivariant schedule ``K(ψ) = K(0) T(ψ)⁻¹`` with ``x̄(ψ) = T(ψ) x̄(0)``
reproduces the direct designs *including* x̄, and grid and equivariant tables agree.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import re
import sys
import tomllib
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .airframe import ROLLING_SPIDER, Airframe, validation_message
from .conventions import N_AUG, N_INPUTS, N_OUTPUTS, N_STATES, SAMPLE_TIME_S, State
from .design import design_tracking, discretized_at_yaw, yaw_rotation, yaw_rotation_aug
from .robustness import robustness_batch
from .schedule import GainSchedule

__all__ = [
    "FORMAT_VERSION",
    "GainTableError",
    "TableSpec",
    "TableSchedule",
    "load_spec",
    "spec_dict",
    "parse_spacing",
    "build_schedule",
    "save_table",
    "load_table",
    "contents_sha256",
    "yaw_rotation",
    "yaw_rotation_aug",
    "equivariant_gains",
    "interpolate_gains",
]

FORMAT_VERSION = 1

_ARRAY_KEYS = ("psi_grid_rad", "K1", "K2", "x_bar", "u_bar", "period_s", "spectral_radius",
               "spectral_radius_mid", "delta1", "delta2")
_STR_KEYS = ("kind", "spec_json", "airframe_json")
_ALL_KEYS = ("format_version",) + _STR_KEYS + _ARRAY_KEYS + ("sha256",)
_ZIP_DATE = (2020, 1, 1, 0, 0, 0)


class GainTableError(ValueError):
    """A gain-table spec or file that cannot be used; the message names the problem."""


# --------------------------------------------------------------------------- rotations

def equivariant_gains(schedule: GainSchedule, yaw_rad: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact gains at any yaw from an ``equivariant`` schedule (docs/design.md §3).

    ``[K1 | K2](ψ) = [K1 | K2](0) · T(ψ)⁻¹``, ``x̄(ψ) = T(ψ) x̄(0)`` with its yaw set to ψ.

    Parameters
    ----------
    schedule : GainSchedule
        ``kind == "equivariant"``.
    yaw_rad : float
        Scheduling yaw ψ (rad); any value (no wrapping needed, T is 2π-periodic).

    Returns
    -------
    K1 : ndarray, shape (4, 12)
    K2 : ndarray, shape (4, 4)
    x_bar : ndarray, shape (12,)
        Its yaw entry equals ``yaw_rad`` as given.
    """
    if schedule.kind != "equivariant":
        raise ValueError("equivariant_gains needs an equivariant schedule")
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    # K T(ψ)⁻¹ = K T(−ψ), T(−ψ) = [[c, s], [−s, c]] on each pair (i, j) of columns.
    k1 = schedule.K1[0].copy()
    k2 = schedule.K2[0].copy()
    for kk, (i, j) in ((k1, (State.X, State.Y)), (k1, (State.VX, State.VY)), (k2, (0, 1))):
        ci, cj = kk[:, i].copy(), kk[:, j].copy()
        kk[:, i] = c * ci - s * cj
        kk[:, j] = s * ci + c * cj
    xb = schedule.x_bar[0].copy()
    x0, y0 = xb[State.X], xb[State.Y]
    xb[State.X], xb[State.Y] = c * x0 - s * y0, s * x0 + c * y0
    xb[State.YAW] = yaw_rad
    return k1, k2, xb


def interpolate_gains(schedule: GainSchedule, s_rad: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation with wrap-around of docs/design.md §3 (reference implementation).

    ``i = floor(s/Δ)``, ``c = (s − ψ_i)/Δ``, ``K = (1 − c) K_i + c K_{i+1}``, ``ψ_N ≡ ψ_0``.
    For an equivariant schedule, the exact gains.

    Parameters
    ----------
    schedule : GainSchedule
    s_rad : float
        Scheduling variable (rad), any value (wrapped into [0, 2π) here).

    Returns
    -------
    K1 : ndarray, shape (4, 12)
    K2 : ndarray, shape (4, 4)
    """
    if schedule.kind == "equivariant":
        k1, k2, _ = equivariant_gains(schedule, s_rad)
        return k1, k2
    n = schedule.n_points
    delta = 2.0 * math.pi / n
    s = float(s_rad) % (2.0 * math.pi)
    i = min(int(s // delta), n - 1)
    c = (s - i * delta) / delta
    j = (i + 1) % n
    return ((1.0 - c) * schedule.K1[i] + c * schedule.K1[j],
            (1.0 - c) * schedule.K2[i] + c * schedule.K2[j])


# --------------------------------------------------------------------------- spec

_SPACING_RE = re.compile(
    r"^\s*(?:(?P<num>\d+)?\s*\*?\s*pi\s*/\s*(?P<den>\d+)|(?P<deg>\d+(?:\.\d+)?)\s*deg)\s*$")


def parse_spacing(text: str) -> tuple[float, int]:
    """Parse a yaw spacing: ``"pi/K"``, ``"2pi/K"`` or ``"<D>deg"``.

    The spacing must divide the circle into a whole number of steps.

    Returns
    -------
    spacing_rad : float
    n_points : int

    Raises
    ------
    ValueError
    """
    m = _SPACING_RE.match(text)
    if not m:
        raise ValueError(f"spacing {text!r}: expected 'pi/K', '2pi/K' or '<D>deg' "
                         "(e.g. 'pi/12', '1deg')")
    if m.group("deg"):
        deg = float(m.group("deg"))
        if deg <= 0:
            raise ValueError(f"spacing {text!r} must be positive")
        n_f = 360.0 / deg
    else:
        num = int(m.group("num") or 1)
        den = int(m.group("den"))
        if num <= 0 or den <= 0:
            raise ValueError(f"spacing {text!r} must be positive")
        n_f = 2.0 * den / num
    n = round(n_f)
    if n < 2 or abs(n - n_f) > 1e-9:
        raise ValueError(f"spacing {text!r} does not divide the circle into a whole number "
                         f"(≥ 2) of steps (2π/Δ = {n_f:.6g})")
    return 2.0 * math.pi / n, n


class TableSpec(BaseModel):
    """What a gain table is built from (a TOML file in ``gains/``).

    Attributes
    ----------
    name : str
        Table id (normally the file stem).
    kind : {"grid", "equivariant"}
        ``grid``: designs at ``ψ_i = i Δ``; ``equivariant``: one design at ψ = 0, exact at
        every yaw through ``K(ψ) = K(0) T(ψ)⁻¹`` (needs equal x/y weights).
    airframe : Airframe
        Overrides of the Rolling Spider fields (TOML table ``[airframe]``).
    q_diag : 16 float
        Diagonal of Q (12 states, then the integrators of x, y, z, ψ), ≥ 0.
    r_diag : 4 float
        Diagonal of R (per (rad²/s²)²), > 0.
    period_s : float
        Sample time T (s).
    spacing : str or None
        Yaw spacing Δ of a grid: ``"pi/3"``, ``"pi/12"``, ``"pi/30"``, ``"1deg"``,
        ``"2pi/7"`` … (see :func:`parse_spacing`). Must be absent for ``equivariant``.
    equilibrium_altitude_m : float
        Altitude h of the design equilibrium, x̄ = (0, 0, −h, 0, 0, ψ, 0 …) (m, > 0).
    scheduling : {"measured_yaw", "reference_yaw"}
        The default scheduling variable recorded for the controller.
    description : str
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    kind: Literal["grid", "equivariant"] = "grid"
    airframe: Airframe = ROLLING_SPIDER
    q_diag: tuple[float, ...] = Field(min_length=N_AUG, max_length=N_AUG)
    r_diag: tuple[float, ...] = Field(min_length=N_INPUTS, max_length=N_INPUTS)
    period_s: float = Field(SAMPLE_TIME_S, gt=0, le=1.0)
    spacing: str | None = None
    equilibrium_altitude_m: float = Field(2.0, gt=0)
    scheduling: Literal["measured_yaw", "reference_yaw"] = "measured_yaw"
    description: str = ""

    @field_validator("q_diag")
    @classmethod
    def _q_nonneg(cls, v):
        if any(x < 0 for x in v):
            raise ValueError("q_diag entries must be ≥ 0")
        return v

    @field_validator("r_diag")
    @classmethod
    def _r_pos(cls, v):
        if any(x <= 0 for x in v):
            raise ValueError("r_diag entries must be > 0")
        return v

    @field_validator("spacing")
    @classmethod
    def _spacing_ok(cls, v):
        if v is not None:
            parse_spacing(v)
        return v

    @model_validator(mode="after")
    def _kind_consistent(self):
        if self.kind == "grid":
            if self.spacing is None:
                raise ValueError("a grid table needs a spacing (e.g. spacing = \"pi/12\")")
        else:
            if self.spacing is not None:
                raise ValueError("an equivariant table has no spacing (one design at ψ = 0)")
            q = self.q_diag
            bad = [f"{a}/{b}" for a, b, i, j in (("x", "y", 0, 1), ("ẋ", "ẏ", 6, 7),
                                                 ("∫x", "∫y", 12, 13)) if q[i] != q[j]]
            if bad:
                raise ValueError("an equivariant table needs equal x/y weights; unequal: "
                                 + ", ".join(bad))
        return self

    @property
    def grid(self) -> np.ndarray:
        """The yaw grid ψ_i (rad), shape (N,)."""
        if self.kind == "equivariant":
            return np.zeros(1)
        _, n = parse_spacing(self.spacing)
        return np.arange(n) * (2.0 * math.pi / n)

    @property
    def position_ned_m(self) -> tuple[float, float, float]:
        """Position part of x̄ (m, NED)."""
        return (0.0, 0.0, -self.equilibrium_altitude_m)


def spec_dict(spec: TableSpec) -> dict:
    """The spec as plain JSON-able data (the airframe as its input fields only)."""
    d = spec.model_dump(mode="json", exclude={"airframe"})
    d["airframe"] = spec.airframe.fingerprint()
    return d


def load_spec(path: str | Path) -> TableSpec:
    """Read a :class:`TableSpec` from a TOML file; ``name`` defaults to the file stem.

    Raises
    ------
    GainTableError
        Unreadable file, TOML syntax error or invalid fields (message names them).
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise GainTableError(f"{path}: cannot read spec: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise GainTableError(f"{path}: not valid TOML: {exc}") from None
    data.setdefault("name", path.stem)
    try:
        return TableSpec.model_validate(data)
    except ValidationError as exc:
        raise GainTableError(f"{path}: invalid spec: {validation_message(exc, 'spec')}") \
            from None


# --------------------------------------------------------------------------- schedule

@dataclass(frozen=True)
class TableSchedule(GainSchedule):
    """A :class:`GainSchedule` with the per-point figures of a gain table.

    Attributes
    ----------
    delta1, delta2 : ndarray, shape (N,)
        1/‖H1‖∞ and 1/‖H2‖∞ at each grid point (docs/design.md §2).
    spectral_radius_mid : ndarray, shape (N,)
        Closed-loop spectral radius at each midpoint ``ψ_i + Δ/2`` with the interpolated
        gains (equals ``spectral_radius`` for an equivariant table).
    spec : TableSpec or None
    """

    delta1: np.ndarray = field(default_factory=lambda: np.zeros(0))
    delta2: np.ndarray = field(default_factory=lambda: np.zeros(0))
    spectral_radius_mid: np.ndarray = field(default_factory=lambda: np.zeros(0))
    spec: TableSpec | None = None


def _design_k(design) -> np.ndarray:
    return np.hstack([design.K1, design.K2])


def build_schedule(spec: TableSpec, progress: bool = False) -> TableSchedule:
    """Design every point of a table (docs/design.md §1–§3).

    Grid points are designed in yaw order; each Newton–Hewer solve starts from the previous
    point's gain rotated by Δ (see :func:`spider_hil.design.design_tracking`) — the same
    result as a cold DARE solve, faster. The H∞ norms (δ1, δ2) of all points are then
    computed at once (:func:`spider_hil.robustness.robustness_batch`).

    Parameters
    ----------
    spec : TableSpec
    progress : bool
        Show a tqdm progress bar on stderr.

    Returns
    -------
    TableSchedule
    """
    from tqdm import tqdm

    af = spec.airframe
    grid = spec.grid
    n = grid.size
    k1 = np.empty((n, N_INPUTS, N_STATES))
    k2 = np.empty((n, N_INPUTS, N_OUTPUTS))
    xb = np.empty((n, N_STATES))
    phi = np.empty((n, N_AUG, N_AUG))
    gamma = np.empty((n, N_AUG, N_INPUTS))
    q = np.diag(spec.q_diag)
    r = np.diag(spec.r_diag)
    k_prev = None
    step_rot_inv = yaw_rotation_aug(-(grid[1] - grid[0])) if n > 1 else None
    u_bar = None
    with tqdm(total=n + 1, desc=f"gains {spec.name}", unit="design", file=sys.stderr,
              disable=not progress, leave=False) as bar:
        for i, psi in enumerate(grid):
            k_init = None if k_prev is None else k_prev @ step_rot_inv
            d = design_tracking(float(psi), q, r, af, spec.period_s, spec.position_ned_m,
                                k_init=k_init)
            k1[i], k2[i], xb[i] = d.K1, d.K2, d.x_bar
            phi[i], gamma[i] = d.phi, d.gamma
            u_bar = d.u_bar
            k_prev = d.K
            bar.update(1)
        bar.set_postfix_str("H∞ norms")
        rb = robustness_batch(phi, gamma, np.concatenate([k1, k2], axis=2), float(u_bar[0]))
        bar.update(1)
    rho = rb["spectral_radius"]
    sched = TableSchedule(kind=spec.kind, psi_grid_rad=grid, K1=k1, K2=k2, x_bar=xb,
                          u_bar=u_bar, period_s=spec.period_s, airframe=af,
                          scheduling=spec.scheduling, spectral_radius=rho,
                          table_id=spec.name, delta1=rb["delta1"], delta2=rb["delta2"],
                          spectral_radius_mid=rho.copy(), spec=spec)
    if spec.kind == "grid":
        object.__setattr__(sched, "spectral_radius_mid", midpoint_spectral_radius(sched))
    return sched


def _rho_batch(psi: np.ndarray, k: np.ndarray, af: Airframe, period_s: float) -> np.ndarray:
    """Closed-loop spectral radius at yaws ``psi`` (N,) with gains ``k`` (N, 4, 16)."""
    mats = [discretized_at_yaw(float(p_), af, period_s) for p_ in psi]
    phi = np.array([m[0] for m in mats])
    gamma = np.array([m[1] for m in mats])
    return np.max(np.abs(np.linalg.eigvals(phi - gamma @ k)), axis=1)


def grid_spectral_radius(schedule: GainSchedule) -> np.ndarray:
    """Closed-loop spectral radius at each grid point, recomputed from the gains and the
    airframe (not read from a file), shape (N,)."""
    k = np.concatenate([schedule.K1, schedule.K2], axis=2)
    return _rho_batch(schedule.psi_grid_rad, k, schedule.airframe, schedule.period_s)


def midpoint_spectral_radius(schedule: GainSchedule) -> np.ndarray:
    """Closed-loop spectral radius at each midpoint ``ψ_i + Δ/2`` of a grid, the plant
    linearised at the midpoint yaw and the gains interpolated as docs/design.md §3 does there
    (the average of the two neighbours, wrapping ψ_N ≡ ψ_0), shape (N,)."""
    n = schedule.n_points
    k = np.concatenate([schedule.K1, schedule.K2], axis=2)
    k_mid = 0.5 * (k + np.roll(k, -1, axis=0))
    psi_mid = (np.arange(n) + 0.5) * (2.0 * math.pi / n)
    return _rho_batch(psi_mid, k_mid, schedule.airframe, schedule.period_s)


# --------------------------------------------------------------------------- files

def _canonical_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def contents_sha256(contents: dict) -> str:
    """sha256 over a table's canonical contents (every key but ``sha256``).

    For each key in sorted order: the key, a NUL, then for arrays their dtype string, shape
    and C-order little-endian bytes (float64/int64), for strings their UTF-8 bytes, then a
    NUL.

    Parameters
    ----------
    contents : dict of str to ndarray or str

    Returns
    -------
    str
        Hex digest.
    """
    h = hashlib.sha256()
    for key in sorted(k for k in contents if k != "sha256"):
        val = contents[key]
        h.update(key.encode() + b"\0")
        if isinstance(val, str):
            h.update(b"str\0" + val.encode("utf-8"))
        else:
            arr = np.asarray(val)
            if arr.dtype.kind in "U":
                h.update(b"str\0" + str(arr[()]).encode("utf-8"))
            else:
                arr = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<"))
                h.update(f"{arr.dtype.str}{arr.shape}\0".encode() + arr.tobytes())
        h.update(b"\0")
    return h.hexdigest()


def _table_contents(schedule: GainSchedule, spec: TableSpec) -> dict:
    n = schedule.n_points
    t = schedule if isinstance(schedule, TableSchedule) else None
    if t is None or t.delta1.shape != (n,):
        raise GainTableError("save_table needs a schedule from build_schedule (with δ1/δ2)")
    return {
        "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
        "kind": schedule.kind,
        "psi_grid_rad": np.asarray(schedule.psi_grid_rad, dtype=np.float64),
        "K1": np.asarray(schedule.K1, dtype=np.float64),
        "K2": np.asarray(schedule.K2, dtype=np.float64),
        "x_bar": np.asarray(schedule.x_bar, dtype=np.float64),
        "u_bar": np.asarray(schedule.u_bar, dtype=np.float64),
        "period_s": np.array(schedule.period_s, dtype=np.float64),
        "spectral_radius": np.asarray(schedule.spectral_radius, dtype=np.float64),
        "spectral_radius_mid": np.asarray(t.spectral_radius_mid, dtype=np.float64),
        "delta1": np.asarray(t.delta1, dtype=np.float64),
        "delta2": np.asarray(t.delta2, dtype=np.float64),
        "spec_json": _canonical_json(spec_dict(spec)),
        "airframe_json": _canonical_json(schedule.airframe.fingerprint()),
    }


def write_npz(path: str | Path, contents: dict) -> None:
    """Write arrays/strings as an uncompressed ``.npz`` with fixed zip timestamps
    (deterministic bytes). Strings become 0-d unicode arrays (no pickle)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
        for key, val in contents.items():
            arr = np.array(val) if isinstance(val, str) else np.asarray(val)
            buf = io.BytesIO()
            np.lib.format.write_array(buf, arr, allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())
    tmp.replace(path)


def save_table(path: str | Path, schedule: GainSchedule, spec: TableSpec) -> str:
    """Write a table file (format version 1); returns its sha256.

    Parameters
    ----------
    path : str or Path
        Destination (``.npz``); written atomically (temp file, then rename).
    schedule : TableSchedule
        From :func:`build_schedule`.
    spec : TableSpec

    Returns
    -------
    str
        The contents checksum stored in the file.
    """
    contents = _table_contents(schedule, spec)
    digest = contents_sha256(contents)
    contents["sha256"] = digest
    write_npz(path, contents)
    return digest


def _read_contents(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            names = set(z.files)
            missing = [k for k in _ALL_KEYS if k not in names]
            if "format_version" in missing:
                raise GainTableError(f"{path}: not a spider-hil gain table (no format_version)")
            version = z["format_version"]
            if version.shape != () or version.dtype.kind not in "iu" or \
                    int(version) != FORMAT_VERSION:
                raise GainTableError(f"{path}: unsupported format version {version!r} "
                                     f"(this code reads version {FORMAT_VERSION})")
            if missing:
                raise GainTableError(f"{path}: missing keys: {', '.join(missing)}")
            extra = sorted(names - set(_ALL_KEYS))
            if extra:
                raise GainTableError(f"{path}: unexpected keys: {', '.join(extra)}")
            out = {}
            for k in _ALL_KEYS:
                try:
                    out[k] = z[k]
                except ValueError as exc:  # object arrays need pickle: refused
                    raise GainTableError(f"{path}: key {k!r} cannot be read without "
                                         f"pickle ({exc}); refusing") from None
            return out
    except GainTableError:
        raise
    except FileNotFoundError:
        raise GainTableError(f"{path}: no such file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise GainTableError(f"{path}: not a gain table (.npz): {exc}") from None


def _str(path: Path, z: dict, key: str) -> str:
    a = z[key]
    if a.dtype.kind != "U" or a.shape != ():
        raise GainTableError(f"{path}: {key} must be a string, got {a.dtype} {a.shape}")
    return str(a[()])


def load_table(path: str | Path, expected_airframe: Airframe | None = None) -> TableSchedule:
    """Load and validate a gain table (never executes code from the file: no pickle).

    Checks, in order: it is a table at all; format version; keys present; checksum; kind;
    shapes and dtypes; NaN/inf; yaw coverage (``ψ_i = i Δ``, ``N Δ = 2π``, no gaps); the
    stored spec and airframe parse; airframe equals ``expected_airframe``; closed-loop
    spectral radius < 1 at every grid point and every midpoint (recomputed from the gains
    and the airframe, not read from the file); for an equivariant table, equal x/y weights.

    Parameters
    ----------
    path : str or Path
    expected_airframe : Airframe, optional
        Refuse a table designed for another airframe.

    Returns
    -------
    TableSchedule

    Raises
    ------
    GainTableError
        The message names the file and the problem.
    """
    path = Path(path)
    z = _read_contents(path)
    stored = _str(path, z, "sha256")
    actual = contents_sha256({k: v for k, v in z.items() if k != "sha256"})
    if stored != actual:
        raise GainTableError(f"{path}: checksum mismatch (stored sha256 {stored[:12]}…, "
                             f"contents hash to {actual[:12]}…): the file was modified or "
                             "corrupted")
    kind = _str(path, z, "kind")
    if kind not in ("grid", "equivariant"):
        raise GainTableError(f"{path}: unknown table kind {kind!r}")
    psi = z["psi_grid_rad"]
    if psi.ndim != 1 or psi.size < 1:
        raise GainTableError(f"{path}: wrong shape: psi_grid_rad has shape {psi.shape}, "
                             "expected (N,)")
    n = psi.size
    expect = {"K1": (n, N_INPUTS, N_STATES), "K2": (n, N_INPUTS, N_OUTPUTS),
              "x_bar": (n, N_STATES), "u_bar": (N_INPUTS,), "period_s": (),
              "spectral_radius": (n,), "spectral_radius_mid": (n,), "delta1": (n,),
              "delta2": (n,), "psi_grid_rad": (n,)}
    for key, shape in expect.items():
        a = z[key]
        if a.dtype.kind != "f":
            raise GainTableError(f"{path}: {key} has dtype {a.dtype}, expected float64")
        if a.shape != shape:
            raise GainTableError(f"{path}: wrong shape: {key} has shape {a.shape}, "
                                 f"expected {shape}")
        if not np.all(np.isfinite(a)):
            raise GainTableError(f"{path}: {key} has NaN or infinite entries")
    if kind == "equivariant":
        if n != 1 or psi[0] != 0.0:
            raise GainTableError(f"{path}: an equivariant table holds exactly one design, "
                                 f"at yaw 0 (found {n} at {psi[:3]})")
    else:
        _check_coverage(path, psi)
    try:
        spec = TableSpec.model_validate_json(_str(path, z, "spec_json"))
        af = Airframe.model_validate(json.loads(_str(path, z, "airframe_json")))
    except (ValidationError, json.JSONDecodeError) as exc:
        raise GainTableError(f"{path}: stored spec/airframe invalid: {exc}") from None
    if expected_airframe is not None and af.fingerprint() != expected_airframe.fingerprint():
        diff = {k: (v, expected_airframe.fingerprint().get(k))
                for k, v in af.fingerprint().items()
                if expected_airframe.fingerprint().get(k) != v}
        raise GainTableError(f"{path}: airframe mismatch: table designed for "
                             + ", ".join(f"{k}={a} (expected {b})" for k, (a, b) in diff.items()))
    if spec.kind != kind:
        raise GainTableError(f"{path}: table kind {kind!r} differs from its spec's "
                             f"{spec.kind!r}")
    try:
        sched = TableSchedule(
            kind=kind, psi_grid_rad=psi.astype(float), K1=z["K1"], K2=z["K2"],
            x_bar=z["x_bar"], u_bar=z["u_bar"], period_s=float(z["period_s"]), airframe=af,
            scheduling=spec.scheduling, spectral_radius=z["spectral_radius"],
            table_id=spec.name, sha256=stored, delta1=z["delta1"], delta2=z["delta2"],
            spectral_radius_mid=z["spectral_radius_mid"], spec=spec)
    except ValueError as exc:
        raise GainTableError(f"{path}: {exc}") from None
    rho = grid_spectral_radius(sched)
    bad = np.flatnonzero(rho >= 1.0)
    if bad.size:
        i = int(bad[0])
        raise GainTableError(
            f"{path}: unstable closed loop at grid point {i} (ψ = {math.degrees(psi[i]):.4g}°): "
            f"spectral radius {rho[i]:.6f} ≥ 1 ({bad.size} point(s) in all)")
    if kind == "grid":
        mid = midpoint_spectral_radius(sched)
        bad = np.flatnonzero(mid >= 1.0)
        if bad.size:
            i = int(bad[0])
            psi_m = math.degrees((i + 0.5) * 2.0 * math.pi / n)
            raise GainTableError(
                f"{path}: unstable closed loop at midpoint {i} (ψ = {psi_m:.4g}°, "
                f"interpolated gains): spectral radius {mid[i]:.6f} ≥ 1 "
                f"({bad.size} midpoint(s) in all)")
    return sched


def _check_coverage(path: Path, psi: np.ndarray) -> None:
    n = psi.size
    if n < 2:
        raise GainTableError(f"{path}: gaps in yaw coverage: a grid table needs ≥ 2 points")
    delta = 2.0 * math.pi / n
    if abs(psi[0]) > 1e-9:
        raise GainTableError(f"{path}: gaps in yaw coverage: grid starts at "
                             f"{math.degrees(psi[0]):.6g}°, not 0")
    steps = np.diff(np.concatenate([psi, [2.0 * math.pi]]))
    bad = np.flatnonzero(np.abs(steps - delta) > 1e-9)
    if bad.size:
        i = int(bad[0])
        raise GainTableError(
            f"{path}: gaps in yaw coverage: step {i} is {math.degrees(steps[i]):.6g}°, "
            f"expected {math.degrees(delta):.6g}° ({n} points must cover [0°, 360°) "
            "uniformly)")

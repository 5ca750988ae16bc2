"""Command payloads of the service: pydantic models, strict JSON parsing, JSON schemas.

Every command (``cmd/<verb>``) and the streamed ``setpoint`` carries a JSON object. Rules:
an empty payload is ``{}``; only JSON objects; unknown fields, ``NaN``/``Infinity`` (and
numbers that overflow to infinity), strings where numbers belong, booleans where numbers
belong and payloads over ``max_bytes`` are errors. Units are SI and in the field names.

Range checks that depend only on the payload live in the models (positive durations, sane
trajectory sizes). Then each verb has one handler in :data:`VERBS`: ``validate`` runs in the
caller's thread (checks that need the configuration or a file: a trajectory inside the
geofence and the speed limit, a gain table that loads), ``apply`` in the loop thread at its
next tick (the checks that need the vehicle's state — mode, join distance — are the
supervisor's, one method per verb; the reply comes from there).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from bridge.flight.turns import side_turn
from bridge.wire import ErrorReply, error
from spider_hil import trajectories as tr
from spider_link.validate import QUAT_NORM_TOL

if TYPE_CHECKING:
    from bridge.flight.config import SafetyConfig

__all__ = [
    "COMMAND_MODELS",
    "VERBS",
    "Verb",
    "CommandError",
    "build_trajectory",
    "check_reference",
    "Mocap",
    "parse_mocap",
    "parse_payload",
    "command_schemas",
    "Arm", "Disarm", "Takeoff", "Land", "Hold", "Goto", "Stop", "Kill", "Gains", "Setpoint",
    "TrajectoryCmd", "StepTraj", "Figure8Traj", "HelixTraj", "LemniscateTraj", "IdentTraj",
]

MAX_PAYLOAD_BYTES = 4096


class CommandError(ValueError):
    """A payload was refused.

    Parameters
    ----------
    error : str
        Human-readable reason.
    field : str or None
        The offending field (dotted path), when there is one.
    """

    def __init__(self, error: str, field: str | None = None):
        super().__init__(error if field is None else f"{field}: {error}")
        self.error = error
        self.field = field

    def as_reply(self) -> ErrorReply:
        """The error reply ``{"ok": False, "error": …, "field": …}``."""
        return error(self.error, self.field)


class _Cmd(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False, strict=True)


Finite = Annotated[float, Field(allow_inf_nan=False)]
Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Len = Annotated[float, Field(ge=-1000, le=1000, allow_inf_nan=False)]
Yaw = Annotated[float, Field(ge=-100.0, le=100.0, allow_inf_nan=False)]
Dur = Annotated[float, Field(gt=0, le=3600, allow_inf_nan=False)]


class Arm(_Cmd):
    """``arm``: DISARMED → ARMED (motors at idle). No fields."""


class Disarm(_Cmd):
    """``disarm``: motors off; only on the ground (ARMED, or after FAILSAFE/KILLED)."""


class Takeoff(_Cmd):
    """``takeoff``: ARMED → TAKEOFF → HOLD at ``altitude_m`` above the ground.

    Attributes
    ----------
    altitude_m : float
        Height above the ground (m, positive up; the hold pose is ``z = -altitude_m``).
    """

    altitude_m: Annotated[float, Field(gt=0.1, le=100, allow_inf_nan=False)] = 1.0


class Land(_Cmd):
    """``land``: descend where the vehicle is and disarm on the ground."""


class Hold(_Cmd):
    """``hold``: stop whatever is flown and hold the current position and yaw."""


class Stop(_Cmd):
    """``stop``: end the trajectory / setpoint stream and hold where the vehicle is."""


class Kill(_Cmd):
    """``kill``: motors off at once, from any state (the vehicle falls)."""


class Gains(_Cmd):
    """``gains``: swap the gain table (DISARMED only).

    Attributes
    ----------
    path : str
        Gain-table file on the service's machine.
    """

    path: str = Field(min_length=1, max_length=1024)


class Goto(_Cmd):
    """``goto``: fly a smooth segment to a pose, then HOLD there.

    Attributes
    ----------
    x_m, y_m, z_m : float
        Target position (m, NED; ``z_m = -1`` is 1 m up).
    yaw_rad : float
        Target yaw (rad).
    duration_s : float or None
        Segment duration (s); None = distance / ``safety.join_speed_mps``.
    """

    x_m: Len
    y_m: Len
    z_m: Len
    yaw_rad: Yaw = 0.0
    duration_s: Dur | None = None


class Setpoint(_Cmd):
    """``setpoint`` (streamed): the reference pose now, optionally with its rates.

    Attributes
    ----------
    x_m, y_m, z_m, yaw_rad : float
        Reference position (m, NED) and yaw (rad).
    vx_mps, vy_mps, vz_mps, yaw_rate_radps : float
        Reference velocity (m/s, NED) and yaw rate (rad/s), feedforward; default 0.
    """

    x_m: Len
    y_m: Len
    z_m: Len
    yaw_rad: Yaw = 0.0
    vx_mps: Annotated[float, Field(ge=-20, le=20, allow_inf_nan=False)] = 0.0
    vy_mps: Annotated[float, Field(ge=-20, le=20, allow_inf_nan=False)] = 0.0
    vz_mps: Annotated[float, Field(ge=-20, le=20, allow_inf_nan=False)] = 0.0
    yaw_rate_radps: Annotated[float, Field(ge=-20, le=20, allow_inf_nan=False)] = 0.0


class _Traj(_Cmd):
    duration_s: Dur | None = None


YawMode = Literal["tangent", "fixed"]


class StepTraj(_Traj):
    """``{"kind": "step"}``: a constant reference (x, y, z, yaw), held for ``duration_s``."""

    kind: Literal["step"]
    x_m: Len
    y_m: Len
    z_m: Len
    yaw_rad: Yaw = 0.0
    duration_s: Dur | None = 10.0


class Figure8Traj(_Traj):
    """``{"kind": "figure8"}``: ``x = x0 + Ax sin(2t/Tp)``, ``y = y0 + Ay sin(t/Tp)``.

    Attributes
    ----------
    ax_m, ay_m : float
        Amplitudes (m).
    period_s : float
        Tp (s); one loop every 2π·Tp.
    z_m : float or None
        Constant altitude (m, NED); None = the vehicle's current altitude.
    x0_m, y0_m : float
        Centre (m, NED).
    yaw : {"tangent", "fixed"}
        Yaw along the path tangent, or ``yaw_rad``.
    yaw_rad : float
        Fixed yaw (rad).
    duration_s : float or None
        Flight time (s); None = one loop (2π·Tp).
    """

    kind: Literal["figure8"]
    ax_m: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = 2.0
    ay_m: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = 2.0
    period_s: Annotated[float, Field(ge=0.5, le=1000, allow_inf_nan=False)] = 10.0
    z_m: Len | None = None
    x0_m: Len = 0.0
    y0_m: Len = 0.0
    yaw: YawMode = "tangent"
    yaw_rad: Yaw = 0.0


class HelixTraj(_Traj):
    """``{"kind": "helix"}``: ``x = x0 + Ax sin(2t/Tp)``, ``y = y0 + Ay cos(2t/Tp)``, climbing.

    Attributes
    ----------
    ax_m, ay_m : float
        Radii (m).
    az_mps : float
        Climb rate (m/s, positive up; ``z = z_m − az_mps·t``).
    period_s : float
        Tp (s).
    z_m : float or None
        Start altitude (m, NED); None = the vehicle's current altitude.
    x0_m, y0_m : float
        Centre (m, NED).
    yaw, yaw_rad
        As for the figure-8.
    duration_s : float or None
        Flight time (s); None = 70 s.
    """

    kind: Literal["helix"]
    ax_m: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = 15.0
    ay_m: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = 15.0
    az_mps: Annotated[float, Field(ge=-5, le=5, allow_inf_nan=False)] = 0.5
    period_s: Annotated[float, Field(ge=0.5, le=1000, allow_inf_nan=False)] = 10.0
    z_m: Len | None = None
    x0_m: Len = 0.0
    y0_m: Len = 0.0
    yaw: YawMode = "tangent"
    yaw_rad: Yaw = 0.0
    duration_s: Dur | None = 70.0


class LemniscateTraj(_Traj):
    """``{"kind": "lemniscate"}``: the figure-8 in x, y while climbing at ``az_mps``.

    Fields as for the figure-8, plus ``az_mps`` (m/s, positive up); ``duration_s`` default 70.
    """

    kind: Literal["lemniscate"]
    ax_m: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = 2.0
    ay_m: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = 2.0
    az_mps: Annotated[float, Field(ge=-5, le=5, allow_inf_nan=False)] = 0.5
    period_s: Annotated[float, Field(ge=0.5, le=1000, allow_inf_nan=False)] = 10.0
    z_m: Len | None = None
    x0_m: Len = 0.0
    y0_m: Len = 0.0
    yaw: YawMode = "tangent"
    yaw_rad: Yaw = 0.0
    duration_s: Dur | None = 70.0


class IdentTraj(_Cmd):
    """``{"kind": "ident"}``: the identification manoeuvre (``spider_hil.trajectories.Ident``):
    climb/descend, x, y and yaw doublets in turn around the start pose (5.85 s by default;
    its length follows from the durations, so there is no ``duration_s``).

    Attributes
    ----------
    x0_m, y0_m, yaw_rad : float
        Start and end pose (m, NED; rad).
    z_m : float or None
        Altitude (m, NED); None = the vehicle's current altitude.
    dz_m, dxy_m, dyaw_rad : float
        Doublet amplitudes (m, m, rad).
    thrust_s, xy_s, yaw_s, gap_s : float
        Doublet durations and the hold between them (s).
    """

    kind: Literal["ident"]
    x0_m: Len = 0.0
    y0_m: Len = 0.0
    z_m: Len | None = None
    yaw_rad: Yaw = 0.0
    dz_m: Annotated[float, Field(ge=0, le=1.0, allow_inf_nan=False)] = 0.12
    dxy_m: Annotated[float, Field(ge=0, le=1.0, allow_inf_nan=False)] = 0.06
    dyaw_rad: Annotated[float, Field(ge=0, le=1.5, allow_inf_nan=False)] = 0.35
    thrust_s: Annotated[float, Field(ge=0.4, le=10, allow_inf_nan=False)] = 1.5
    xy_s: Annotated[float, Field(ge=0.4, le=10, allow_inf_nan=False)] = 0.9
    yaw_s: Annotated[float, Field(ge=0.4, le=10, allow_inf_nan=False)] = 1.8
    gap_s: Annotated[float, Field(ge=0, le=5, allow_inf_nan=False)] = 0.15


_TRAJ_KINDS: dict[str, type[_Cmd]] = {
    "step": StepTraj, "figure8": Figure8Traj, "helix": HelixTraj, "lemniscate": LemniscateTraj,
    "ident": IdentTraj,
}


class TrajectoryCmd(_Cmd):
    """``trajectory``: fly a named trajectory (``kind`` + its parameters), then HOLD at its end.

    The payload is flat: ``{"kind": "figure8", "ax_m": 2, "ay_m": 2, "period_s": 10,
    "duration_s": 62.8}``; :attr:`spec` holds the validated kind-specific model.
    """

    spec: StepTraj | Figure8Traj | HelixTraj | LemniscateTraj | IdentTraj = Field(
        discriminator="kind")


COMMAND_MODELS: dict[str, type[BaseModel]] = {
    "arm": Arm,
    "disarm": Disarm,
    "takeoff": Takeoff,
    "land": Land,
    "hold": Hold,
    "goto": Goto,
    "trajectory": TrajectoryCmd,
    "stop": Stop,
    "kill": Kill,
    "gains": Gains,
    "setpoint": Setpoint,
}


def _nan_constant(name: str) -> float:
    # NaN / Infinity literals become NaN here; _check_finite then names the field.
    return math.nan


_JSON_WS = " \t\n\r"


def _decode(raw: bytes | str | dict | None, max_bytes: int) -> dict:
    if raw is None:
        return {}
    if isinstance(raw, dict):
        return raw
    if isinstance(raw, bytes | bytearray | memoryview):
        raw = bytes(raw)
        if len(raw) > max_bytes:
            raise CommandError(f"payload too large: {len(raw)} bytes > {max_bytes}")
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise CommandError("payload is not UTF-8 text") from None
    elif isinstance(raw, str):
        text = raw
        if len(text.encode("utf-8", "surrogatepass")) > max_bytes:
            raise CommandError(f"payload too large: > {max_bytes} bytes")
    else:
        raise CommandError(f"payload must be JSON text, not {type(raw).__name__}")
    # Only JSON's own whitespace (RFC 8259: space, tab, LF, CR) may surround a payload or
    # make it empty: str.strip() would also take \x0b, \x1c, U+2003, … and accept them
    # as an empty command.
    # (json.loads is as strict about what surrounds the object)
    if not text.strip(_JSON_WS):
        return {}
    try:
        obj = json.loads(text, parse_constant=_nan_constant)
    except RecursionError:
        raise CommandError("malformed JSON: nested too deeply") from None
    except ValueError as exc:
        raise CommandError(f"malformed JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise CommandError(f"payload must be a JSON object, not {type(obj).__name__}")
    return obj


def _first_error(exc: ValidationError, prefix: tuple = ()) -> CommandError:
    err = exc.errors()[0]
    loc = [str(p) for p in (*prefix, *err["loc"])]
    # drop the discriminator tag pydantic inserts into union locations
    if len(loc) >= 2 and loc[0] == "spec":
        loc = loc[2:] if loc[1] in _TRAJ_KINDS else loc[1:]
    field = ".".join(loc) or None
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        msg = "unknown field"
    elif err["type"] == "finite_number":
        msg = "must be a finite number (no NaN or infinity)"
    got = err.get("input")
    if err["type"] not in ("missing", "extra_forbidden") and not isinstance(got, dict | list):
        msg += f" (got {got!r})"
    return CommandError(msg, field)


def parse_payload(verb: str, raw: bytes | str | dict | None,
                  max_bytes: int = MAX_PAYLOAD_BYTES) -> BaseModel:
    """Validate a command payload.

    Parameters
    ----------
    verb : str
        A key of :data:`COMMAND_MODELS`.
    raw : bytes, str, dict or None
        The payload: JSON text (bytes must be UTF-8), an already-decoded dict, or None/empty
        for ``{}``.
    max_bytes : int
        Largest accepted payload (bytes).

    Returns
    -------
    BaseModel
        An instance of ``COMMAND_MODELS[verb]``.

    Raises
    ------
    CommandError
        With ``error`` and ``field`` (None when the payload as a whole is wrong).
    """
    model = COMMAND_MODELS.get(verb)
    if model is None:
        raise CommandError(f"unknown command {verb!r}; known: {', '.join(COMMAND_MODELS)}",
                           "verb")
    obj = _decode(raw, max_bytes)
    _check_finite(obj)
    if model is TrajectoryCmd:
        kind = obj.get("kind")
        if kind is None:
            raise CommandError(f"missing (one of {', '.join(_TRAJ_KINDS)})", "kind")
        if not isinstance(kind, str) or kind not in _TRAJ_KINDS:
            raise CommandError(f"unknown trajectory kind {kind!r}; known: "
                               f"{', '.join(_TRAJ_KINDS)}", "kind")
        try:
            return TrajectoryCmd(spec=_TRAJ_KINDS[kind].model_validate(obj, strict=True))
        except ValidationError as exc:
            raise _first_error(exc) from None
    try:
        return model.model_validate(obj, strict=True)
    except ValidationError as exc:
        raise _first_error(exc) from None


class Mocap(_Cmd):
    """``mocap`` (streamed): an external motion-capture pose for the estimator.

    Attributes
    ----------
    t_s : float
        Vehicle time of the pose (s).
    pos_ned_m : list of 3 float
        NED position (m).
    q_wxyz : list of 4 float
        Unit quaternion ``[w, x, y, z]`` of ``R_ned_frd`` (norm within
        ``spider_link.validate.QUAT_NORM_TOL`` = 0.01 of 1, as over MAVLink).
    """

    t_s: Finite
    pos_ned_m: list[Finite] = Field(min_length=3, max_length=3)
    q_wxyz: list[Finite] = Field(min_length=4, max_length=4)

    @model_validator(mode="after")
    def _unit(self) -> Mocap:
        if abs(math.sqrt(sum(v * v for v in self.q_wxyz)) - 1.0) > QUAT_NORM_TOL:
            raise ValueError("q_wxyz must be a unit quaternion")
        return self


def parse_mocap(raw: bytes | str | dict | None, max_bytes: int = MAX_PAYLOAD_BYTES) -> Mocap:
    """Validate a ``mocap`` payload (the same JSON rules as commands).

    Raises
    ------
    CommandError
    """
    obj = _decode(raw, max_bytes)
    _check_finite(obj)
    try:
        return Mocap.model_validate(obj, strict=True)
    except ValidationError as exc:
        raise _first_error(exc) from None


def _check_finite(obj: Any, path: str = "") -> None:
    if isinstance(obj, float) and not math.isfinite(obj):
        raise CommandError("must be a finite number (no NaN or infinity)", path or None)
    if isinstance(obj, dict):
        for k, v in obj.items():
            _check_finite(v, f"{path}.{k}" if path else str(k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _check_finite(v, f"{path}[{i}]")


def command_schemas() -> dict:
    """JSON schema of every command payload (served at ``schema``).

    Returns
    -------
    dict
        ``{verb: schema}``; ``trajectory`` is a ``oneOf`` over the kinds, tagged by ``kind``.
    """
    out: dict[str, Any] = {}
    for verb, model in COMMAND_MODELS.items():
        if model is TrajectoryCmd:
            out[verb] = {
                "title": "trajectory",
                "description": (TrajectoryCmd.__doc__ or "").strip().splitlines()[0],
                "oneOf": [m.model_json_schema() for m in _TRAJ_KINDS.values()],
                "discriminator": {"propertyName": "kind"},
            }
        else:
            out[verb] = model.model_json_schema()
    return out


# -- validation that needs the configuration ------------------------------------------
_CHECK_DT_S = 0.05  # reference sampling step for geofence / speed checks (s)


def build_trajectory(cmd: TrajectoryCmd, z_now_m: float) -> tr._TrajectoryBase:
    """Turn a validated ``trajectory`` command into a :mod:`spider_hil.trajectories` object.

    Parameters
    ----------
    cmd : TrajectoryCmd
    z_now_m : float
        Current altitude (m, NED), used where the command leaves ``z_m`` unset.

    Returns
    -------
    trajectory
        Finite duration (a figure-8 without ``duration_s`` flies one loop).

    Raises
    ------
    CommandError
    """
    spec = cmd.spec
    d = spec.model_dump()
    if "z_m" in d and d["z_m"] is None:
        d["z_m"] = float(z_now_m)
    if d.get("duration_s") is None and isinstance(spec, Figure8Traj):
        d["duration_s"] = 2.0 * math.pi * spec.period_s
    try:
        return tr.parse_trajectory(d)
    except tr.TrajectoryError as exc:
        raise CommandError(str(exc)) from None


_AXIS_FIELD = {"step": ("x_m", "y_m", "z_m"), "segment": ("x_m", "y_m", "z_m"),
               "figure8": ("ax_m", "ay_m", "z_m"), "lemniscate": ("ax_m", "ay_m", "az_mps"),
               "helix": ("ax_m", "ay_m", "az_mps")}


def check_reference(traj, safety: SafetyConfig, kind: str | None = None) -> None:
    """Refuse a reference that leaves the geofence or exceeds the speed limit anywhere.

    Samples the whole trajectory every 50 ms (vectorised).

    Parameters
    ----------
    traj : trajectory
        Finite duration.
    safety : SafetyConfig
    kind : str or None
        Command kind, to name the field that is out of range.

    Raises
    ------
    CommandError
        Naming the first point outside the box or the peak speed.
    """
    dur = traj.duration_s
    if dur is None:
        raise CommandError("trajectory must have a finite duration_s", "duration_s")
    n = max(2, int(math.ceil(dur / _CHECK_DT_S)) + 1)
    s = traj.sample(np.linspace(0.0, dur, n))
    lo = np.asarray(safety.geofence_min_ned_m)
    hi = np.asarray(safety.geofence_max_ned_m)
    out = (s.pos_m < lo) | (s.pos_m > hi)
    if np.any(out):
        i, axis = (int(v[0]) for v in np.nonzero(out))
        p = s.pos_m[i]
        names = _AXIS_FIELD.get(kind or "", (None, None, None))
        raise CommandError(
            f"leaves the geofence at t={s.t_s[i]:.2f} s: {'xyz'[axis]}={p[axis]:.3f} m outside "
            f"[{lo[axis]:g}, {hi[axis]:g}] (safety.geofence_*_ned_m)", names[axis])
    speed = np.linalg.norm(s.vel_mps, axis=-1)
    vmax = float(np.max(speed))
    if vmax > safety.max_speed_mps:
        raise CommandError(f"peak speed {vmax:.2f} m/s exceeds safety.max_speed_mps "
                           f"{safety.max_speed_mps:g}", "duration_s" if kind in
                           ("step", "segment", None) else "period_s")


# -- one handler per verb ----------------------------------------------------------------
@dataclasses.dataclass(frozen=True, slots=True)
class Verb:
    """One command's two halves.

    Attributes
    ----------
    validate : callable
        ``validate(service, model) -> arg`` in the caller's thread
        (``FlightService.submit``): the checks that need the configuration or a file;
        raises :class:`CommandError`. ``arg`` is what the loop applies.
    apply : callable
        ``apply(loop, arg, fresh) -> reply`` in the loop thread (``ControlLoop``) at its
        next tick, after ``loop.sup.at(…)`` gave the supervisor the tick's time and
        estimate: the supervisor's decision and what goes with it; ``fresh`` is whether
        the link is fresh now (``Supervisor.link_fresh``).
    urgent : bool
        Goes ahead of the commands queued before it (``kill``).
    """

    validate: Callable[[Any, Any], Any]
    apply: Callable[[Any, Any, bool], dict]
    urgent: bool = False


def _as_parsed(svc, model):
    return model


def _trajectory(svc, model: TrajectoryCmd):
    z_m = float(svc.current_x()[2])
    with side_turn():  # sampling the reference is Python work: in the loop's slack (turns.py)
        traj = build_trajectory(model, z_m)
        check_reference(traj, svc.config.safety, model.spec.kind)
    return traj


def _load_gains(svc, model: Gains):
    # the mode (DISARMED only) is checked once, in the loop thread (_swap_gains)
    return svc.load_gains(model.path)


def _recorder_problem(svc, _model):
    # the recorder's folder is probed here, in the caller's thread (a file is created,
    # written and removed): no file-system call in the loop thread, where a slow disk
    # would stretch the tick (every vehicle's, in a shared loop)
    return svc.recorder_problem()


def _arm(loop, recorder_problem: str | None, fresh: bool) -> dict:
    return loop.sup.arm(loop.arm_checks(fresh, recorder_problem))


def _kill(loop, _cmd, _fresh: bool) -> dict:
    res = loop.sup.kill()
    # the vehicle's own cut too: obeyed whoever owns it (a service that only observes a
    # vehicle another controller flies can still stop it)
    res["kill_command_sent"] = bool(loop.backend.kill_now())
    return res


def _swap_gains(loop, arg, _fresh: bool) -> dict:
    sup = loop.sup
    if not sup.may_swap_gains():
        return sup.refuse("gains", "gain tables can only be swapped while DISARMED "
                                   f"(mode is {sup.mode.value})")
    return loop.on_gains(arg) if loop.on_gains else error("gain swap not supported")


#: Every verb the loop applies: the ``cmd/<verb>`` commands, and the service's own
#: ``shutdown`` (``FlightService.shutdown``) and ``reset`` (``FlightService.reset_vehicle``).
VERBS: dict[str, Verb] = {
    "arm": Verb(_recorder_problem, _arm),
    "disarm": Verb(_as_parsed, lambda loop, _cmd, _fresh: loop.sup.disarm()),
    "takeoff": Verb(_as_parsed, lambda loop, cmd, _fresh: loop.sup.takeoff(cmd)),
    "land": Verb(_as_parsed, lambda loop, _cmd, _fresh: loop.sup.land()),
    "hold": Verb(_as_parsed, lambda loop, _cmd, fresh: loop.sup.hold("hold", fresh)),
    "stop": Verb(_as_parsed, lambda loop, _cmd, fresh: loop.sup.hold("stop", fresh)),
    "goto": Verb(_as_parsed, lambda loop, cmd, _fresh: loop.sup.goto(cmd)),
    "trajectory": Verb(_trajectory, lambda loop, traj, _fresh: loop.sup.trajectory(traj)),
    "kill": Verb(_as_parsed, _kill, urgent=True),
    "gains": Verb(_load_gains, _swap_gains),
    "shutdown": Verb(_as_parsed, lambda loop, why, _fresh: loop.sup.shutdown(why)),
    "reset": Verb(_as_parsed, lambda loop, x0, _fresh: loop.reset_vehicle(x0)),
}

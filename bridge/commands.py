"""Command payloads of the service: pydantic models, strict JSON parsing, JSON schemas.

Every command (``cmd/<verb>``) and the streamed ``setpoint`` carries a JSON object. Rules:
an empty payload is ``{}``; only JSON objects; unknown fields, ``NaN``/``Infinity`` (and
numbers that overflow to infinity), strings where numbers belong, booleans where numbers
belong and payloads over ``max_bytes`` are errors. Units are SI and in the field names.

Range checks that depend only on the payload live here (positive durations, sane
trajectory sizes); checks that depend on the configuration (geofence, altitude limit) are
done by the service, and those that depend on the vehicle's state (join distance, mode) by
the supervisor.
"""

from __future__ import annotations

import json
import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from spider_link.validate import QUAT_NORM_TOL

from .wire import ErrorReply, error

__all__ = [
    "COMMAND_MODELS",
    "CommandError",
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

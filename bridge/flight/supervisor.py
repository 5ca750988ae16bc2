"""The safety supervisor: a pure state machine (no IO, no clock of its own).

States::

    DISARMED → ARMED (motors idle) → TAKEOFF → HOLD ⇄ TRACKING → LANDING → DISARMED
                 plus FAILSAFE (link lost) and KILLED (motors cut)

The loop calls :meth:`Supervisor.tick` every period with the state estimate, the vehicle
time ``t_s`` (plant time in lockstep, loop time in real time) and wall-clock ages (link,
setpoint stream); commands come in through one method per verb (:meth:`Supervisor.arm`,
:meth:`Supervisor.takeoff`, …, called by :data:`bridge.flight.commands.VERBS` at
:meth:`Supervisor.at` the tick's time and estimate) and :meth:`Supervisor.setpoint`. The
supervisor decides the mode, whether the motors are off, idle or under control, whether
the controller's integrator is frozen, and the reference (:meth:`Supervisor.fill_ref`).
Every transition is reported through ``on_event`` as a :class:`bridge.wire.Event`
``{"t", "from", "to", "reason"}``.

Rules
-----
- only DISARMED accepts ``arm`` and gain-table swaps (:meth:`Supervisor.may_swap_gains`);
- a trajectory that starts farther than ``join_tolerance_m`` from the vehicle is preceded
  by a smooth joining segment, or refused (with the distance) beyond
  ``max_join_distance_m``;
- no fresh observation for ``link_timeout_s`` → FAILSAFE: the reference stops (hold the
  last pose, or descend, by ``on_link_loss``); it ends DISARMED on touchdown while an
  estimate is still available (a distrusted link), and in any case after the backstop
  ``SafetyConfig.failsafe_backstop_s`` (a landing from the ceiling + 1 s: vehicle time
  while an estimate moves, wall time when none does);
- geofence, tilt or speed breach → LANDING or KILLED by ``on_breach``;
- ``kill`` → KILLED from any state, at once;
- landing ends in DISARMED on the ground; a trajectory's end → HOLD at its end pose; a
  setpoint stream older than ``setpoint_timeout_s`` → HOLD at the last setpoint.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable

import numpy as np

# build_trajectory and check_reference: validation in the caller's thread (bridge.flight.commands),
# here too for the callers that know them from here
from bridge.flight.commands import Goto, Setpoint, Takeoff, build_trajectory, check_reference
from bridge.flight.config import (
    LAND_BELOW_M,
    LANDED_SETTLE_S,
    TAKEOFF_LIFTOFF_GRACE_S,
    TAKEOFF_REACHED_M,
    SafetyConfig,
)
from bridge.wire import ErrorReply, error, event, reply
from spider_hil import trajectories as tr
from spider_hil.conventions import State

__all__ = ["Mode", "Supervisor", "build_trajectory", "check_reference", "MotorState"]


class Mode(enum.Enum):
    """Supervisor states (published as the name in capitals)."""

    DISARMED = "DISARMED"
    ARMED = "ARMED"
    TAKEOFF = "TAKEOFF"
    HOLD = "HOLD"
    TRACKING = "TRACKING"
    LANDING = "LANDING"
    FAILSAFE = "FAILSAFE"
    KILLED = "KILLED"


class MotorState(enum.IntEnum):
    """What the loop sends: motors off, at idle, or the controller's command."""

    OFF = 0
    IDLE = 1
    CONTROL = 2


_FLYING = frozenset({Mode.TAKEOFF, Mode.HOLD, Mode.TRACKING, Mode.LANDING})


def _in_box(p, safety: SafetyConfig) -> str | None:
    for i, axis in enumerate("xyz"):
        lo, hi = safety.geofence_min_ned_m[i], safety.geofence_max_ned_m[i]
        if not lo <= p[i] <= hi:
            return f"{axis}={p[i]:.3f} m outside [{lo:g}, {hi:g}]"
    return None


class Supervisor:
    """The safety state machine.

    Parameters
    ----------
    safety : SafetyConfig
    omega_sq_max : float
        ω_max² (rad²/s²), for the idle command.
    on_event : callable or None
        Called with ``{"t": float, "from": str, "to": str, "reason": str}`` on every
        transition (and, with ``"rejected": verb``, on state refusals).

    Attributes
    ----------
    mode : Mode
    motors : MotorState
    freeze_integrator : bool
        True while the vehicle is on the ground (no wind-up) or not under control — except
        in TAKEOFF: there the integrators raise the thrust until the vehicle leaves the
        floor, which a vehicle heavier than the gains' airframe needs (the proportional
        command alone tops out near 1.23× the design's hover thrust at 2 m of altitude
        error).
    idle_omega_sq : float
        Per-rotor ω² at idle (rad²/s²).
    """

    def __init__(self, safety: SafetyConfig, omega_sq_max: float,
                 on_event: Callable[[dict], None] | None = None):
        self.safety = safety
        self.idle_omega_sq = (safety.idle_omega_frac ** 2) * float(omega_sq_max)
        self.on_event = on_event or (lambda ev: None)
        self.mode = Mode.DISARMED
        self.motors = MotorState.OFF
        self.freeze_integrator = True
        self._hold = [0.0, 0.0, 0.0, 0.0]  # hold pose x, y, z, yaw
        self._traj = None  # active reference trajectory (time since _t0)
        self._t0 = 0.0
        self._traj_end_pose: tuple | None = None
        self._setpoint = None  # list of 11 (Ref order) while streaming
        self._t_s = 0.0
        self._wall_s = 0.0
        self._armed_t = 0.0
        # when FAILSAFE began, or last had a fresh sample: the backstop counts from there,
        # on the vehicle's clock and on the wall clock (Supervisor._backstop_over)
        self._failsafe_wall = 0.0
        self._failsafe_t = 0.0
        self._failsafe_lands = safety.on_link_loss == "land"  # this FAILSAFE's reference
        self._landed_since: float | None = None
        self._reset_controller = False
        self._x = np.zeros(12)
        self._xl = [0.0] * 12  # the same state as plain floats (read by the rules)
        self._traj_dur: float | None = None
        self._battery_v: float | None = None
        self._battery_warned = False
        #: why the service is stopping (set by the ``shutdown`` request); from then on only
        #: ``land``, ``disarm`` and ``kill`` are accepted
        self.stopping: str | None = None

    # -- helpers ---------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        """Motors may spin (idle or under control)."""
        return self.motors != MotorState.OFF

    def _go(self, to: Mode, reason: str) -> None:
        frm = self.mode
        self.mode = to
        if to in (Mode.DISARMED, Mode.KILLED):
            self.motors = MotorState.OFF
            self._traj = None
            self._traj_dur = None
            self._setpoint = None
        elif to == Mode.ARMED:
            self.motors = MotorState.IDLE
        else:
            self.motors = MotorState.CONTROL
        if to == Mode.TAKEOFF:
            self._reset_controller = True
        self._landed_since = None
        self.on_event(event(self._t_s, frm.value, to.value, reason))

    def refuse(self, verb: str, msg: str, field: str | None = None) -> ErrorReply:
        """Refuse ``verb``: an event (``"rejected": verb``) and the error reply."""
        self.on_event(event(self._t_s, self.mode.value, self.mode.value,
                            f"rejected {verb}: {msg}", rejected=verb))
        return error(msg, field)

    def _set_x(self, x: np.ndarray) -> None:
        self._x = x
        self._xl = x.tolist()

    def _pose(self) -> tuple[float, float, float, float]:
        x = self._xl
        return (x[0], x[1], x[2], x[5])  # x, y, z, ψ (State order)

    def _set_hold(self, pose) -> None:
        self._traj = None
        self._traj_dur = None
        self._setpoint = None
        self._hold[:] = [float(v) for v in pose[:4]]

    def _start(self, traj, t_s: float) -> None:
        self._setpoint = None
        self._traj = traj
        self._traj_dur = traj.duration_s  # trajectories are immutable
        self._t0 = t_s
        self._traj_end_pose = traj.end_pose()

    def _landed(self) -> bool:
        x = self._xl
        return x[2] >= -self.safety.landed_z_m and abs(x[8]) < 0.1  # z, ż

    def pop_controller_reset(self) -> bool:
        """True once after a takeoff starts (the loop then resets the controller)."""
        r = self._reset_controller
        self._reset_controller = False
        return r

    def may_swap_gains(self) -> bool:
        """Gain tables may be swapped only while DISARMED."""
        return self.mode == Mode.DISARMED

    def reference_pose(self) -> tuple[float, float, float, float]:
        """The reference ``(x, y, z, ψ)`` now."""
        buf = np.zeros(11)
        self.fill_ref(self._t_s, buf)
        return (float(buf[0]), float(buf[1]), float(buf[2]), float(buf[3]))

    # -- reference -------------------------------------------------------------------------
    def fill_ref(self, t_s: float, out: np.ndarray) -> np.ndarray:
        """Write the reference 11-vector (:class:`spider_hil.conventions.Ref`) at ``t_s``.

        Parameters
        ----------
        t_s : float
            Vehicle time (s).
        out : ndarray, shape (11,)
            Written in place.
        """
        if self._traj is not None:
            return self._traj.fill_ref(t_s - self._t0, out)
        if self._setpoint is not None:
            out[:8] = self._setpoint
            out[8:] = 0.0
            return out
        h = self._hold
        out[0], out[1], out[2], out[3] = h[0], h[1], h[2], h[3]
        out[4:] = 0.0
        return out

    # -- commands (one method per verb; bridge.flight.commands.VERBS calls them from the loop) --
    def at(self, t_s: float, wall_s: float, x: np.ndarray) -> None:
        """The vehicle time, wall time (s) and state estimate (shape (12,)) the commands of
        this tick are applied at."""
        self._t_s, self._wall_s = t_s, wall_s
        self._set_x(x)

    def link_fresh(self, obs_age_s: float) -> bool:
        """The one rule of a fresh link: the newest observation arrived at most
        ``safety.link_timeout_s`` ago (wall time, s)."""
        return obs_age_s <= self.safety.link_timeout_s

    def request(self, verb: str, cmd, t_s: float, wall_s: float, x: np.ndarray,
                fresh: bool = True) -> dict:
        """Apply a validated command as the loop would, without one (tests, tools).

        The loop applies commands through :data:`bridge.flight.commands.VERBS` (which adds what
        only the loop knows: the link's and the recorder's arm verdicts, the vehicle's own
        cut); this is the supervisor's share of it.

        Parameters
        ----------
        verb : str
            ``arm``, ``disarm``, ``takeoff``, ``land``, ``hold``, ``stop``, ``goto``,
            ``trajectory``, ``kill``, ``shutdown``.
        cmd : BaseModel, trajectory or str
            The parsed payload; for ``trajectory`` the built (and checked) trajectory
            object (:func:`build_trajectory`, :func:`check_reference`); for ``shutdown``
            why.
        t_s, wall_s : float
            Vehicle time and wall time (s).
        x : ndarray, shape (12,)
            State estimate.
        fresh : bool
            Whether the link is currently fresh (:meth:`link_fresh`).

        Returns
        -------
        dict
            A :class:`bridge.wire.Reply` or :class:`bridge.wire.ErrorReply`.
        """
        self.at(t_s, wall_s, x)
        if verb == "arm":
            return self.arm(self.arm_checks(fresh))
        if verb in ("hold", "stop"):
            return self.hold(verb, fresh)
        bare = {"kill": self.kill, "disarm": self.disarm, "land": self.land}
        if verb in bare:
            return bare[verb]()
        given = {"takeoff": self.takeoff, "goto": self.goto, "trajectory": self.trajectory,
                 "shutdown": self.shutdown}
        if verb in given:
            return given[verb](cmd)
        return self.refuse(verb, f"unknown command {verb!r}", "verb")

    def _stopping_refusal(self, verb: str) -> dict | None:
        """Once the service is stopping only ``land``, ``disarm`` and ``kill`` go on."""
        if self.stopping is None:
            return None
        return self.refuse(verb, f"service stopping ({self.stopping}): only land, disarm "
                                 "and kill are accepted")

    def arm_checks(self, fresh: bool, link: str | None = None,
                   recorder: str | None = None) -> list[str]:
        """Every reason not to arm now, the most telling first (empty: arm).

        Parameters
        ----------
        fresh : bool
            Whether the link is fresh (:meth:`link_fresh`).
        link : str or None
            Why the backend refuses to arm (its ``arm_allowed``: the link's quality, the
            relay's state), or None.
        recorder : str or None
            Why the flight recorder could not record a flight (``FlightRecorder.check``),
            or None.

        Returns
        -------
        list of str
            The link's verdict, the battery (:meth:`battery_refusal`), the recorder, then
            the supervisor's own: the mode, a fresh observation, on the ground, inside the
            geofence, level. Outside DISARMED the mode is the last reason (the vehicle's
            pose is no reason then).
        """
        why = []
        if link is not None:
            why.append(f"link not ready to arm: {link}")
        if (low := self.battery_refusal()) is not None:
            why.append(low)
        if recorder is not None:
            why.append(f"recorder not ready: {recorder}")
        m = self.mode
        if m != Mode.DISARMED:
            why.append(f"only DISARMED accepts arm (mode is {m.value})")
            return why
        x = self._xl
        if not fresh:
            why.append("no fresh observation from the vehicle (link down)")
        if not self._landed():
            why.append(f"vehicle not on the ground (z={x[State.Z]:.3f} m)")
        if box := _in_box((x[0], x[1], x[2]), self.safety):
            why.append(f"vehicle outside the geofence: {box}")
        tilt = max(abs(x[State.ROLL]), abs(x[State.PITCH]))
        if tilt > 0.2:
            why.append(f"vehicle not level (tilt {tilt:.2f} rad)")
        return why

    def arm(self, why: list[str]) -> dict:
        """``arm``: DISARMED → ARMED, unless ``why`` (:meth:`arm_checks`) names a reason;
        the refusal names them all, the first first."""
        if (no := self._stopping_refusal("arm")) is not None:
            return no
        if why:
            return self.refuse("arm", "; ".join(why))
        self._set_hold(self._pose())
        self._armed_t = self._t_s
        self._go(Mode.ARMED, "arm command")
        return reply(self.mode.value)

    def disarm(self) -> dict:
        """``disarm``: motors off on the ground (ARMED, KILLED, a landed FAILSAFE)."""
        m = self.mode  # not refused while stopping: a stop may end on the ground
        if m == Mode.DISARMED:
            return reply(m.value, note="already disarmed")
        if m in (Mode.ARMED, Mode.KILLED) or (m == Mode.FAILSAFE and self._landed()):
            self._go(Mode.DISARMED, "disarm command")
            return reply(self.mode.value)
        return self.refuse("disarm", f"cannot disarm in flight (mode {m.value}); "
                                     "use land, or kill to cut the motors")

    def takeoff(self, cmd: Takeoff) -> dict:
        """``takeoff``: ARMED → TAKEOFF, a min-jerk climb to ``cmd.altitude_m``."""
        if (no := self._stopping_refusal("takeoff")) is not None:
            return no
        m, s = self.mode, self.safety
        if m != Mode.ARMED:
            return self.refuse("takeoff", f"only ARMED accepts takeoff (mode is {m.value})")
        alt = float(cmd.altitude_m)
        if alt > s.max_altitude_m:
            return self.refuse("takeoff", f"altitude {alt:g} m above safety.max_altitude_m "
                                          f"{s.max_altitude_m:g}", "altitude_m")
        if -alt < s.geofence_min_ned_m[2]:
            return self.refuse("takeoff", f"altitude {alt:g} m is above the geofence ceiling "
                                          f"z={s.geofence_min_ned_m[2]:g}", "altitude_m")
        p0 = self._pose()
        start = (p0[0], p0[1], min(p0[2], 0.0), p0[3])
        end = (p0[0], p0[1], -alt, p0[3])
        dur = tr.min_jerk_duration_s(start, end, s.takeoff_speed_mps * 1.875)
        self._start(tr.Segment(start=start, end=end, duration_s=dur), self._t_s)
        self._go(Mode.TAKEOFF, f"takeoff to {alt:g} m")
        return reply(self.mode.value, altitude_m=alt, duration_s=round(dur, 3))

    def land(self) -> dict:
        """``land``: descend where the vehicle is and disarm on the ground (ARMED: disarm)."""
        m = self.mode
        if m == Mode.ARMED:
            self._go(Mode.DISARMED, "land command while on the ground")
            return reply(self.mode.value)
        if m in (Mode.DISARMED, Mode.KILLED):
            return self.refuse("land", f"not flying (mode {m.value})")
        if m == Mode.LANDING:
            return reply(m.value, note="already landing")
        dur = self._begin_landing(self._t_s)
        self._go(Mode.LANDING, "land command")
        return reply(self.mode.value, duration_s=round(dur, 3))

    def hold(self, verb: str, fresh: bool) -> dict:
        """``hold`` and ``stop`` (``verb``): hold the current pose (not in FAILSAFE while the
        link is still down)."""
        if (no := self._stopping_refusal(verb)) is not None:
            return no
        m = self.mode
        if m in (Mode.DISARMED, Mode.ARMED, Mode.KILLED):
            return self.refuse(verb, f"not flying (mode {m.value})")
        if m == Mode.FAILSAFE and not fresh:
            return self.refuse(verb, "link still down; FAILSAFE continues")
        self._set_hold(self._pose())
        self._go(Mode.HOLD, f"{verb} command")
        return reply(self.mode.value, hold=[round(v, 4) for v in self._hold],
                     stopping=self.stopping)

    def goto(self, cmd: Goto) -> dict:
        """``goto``: HOLD/TRACKING → TRACKING, a min-jerk segment to the target pose."""
        if (no := self._stopping_refusal("goto")) is not None:
            return no
        m, s = self.mode, self.safety
        if m not in (Mode.HOLD, Mode.TRACKING):
            return self.refuse("goto", f"only HOLD or TRACKING accept goto (mode is {m.value})")
        p0 = self._pose()
        end = (cmd.x_m, cmd.y_m, cmd.z_m, cmd.yaw_rad)
        why = _in_box(end, s)
        if why:
            return self.refuse("goto", f"target outside the geofence: {why}",
                               {"x": "x_m", "y": "y_m", "z": "z_m"}[why[0]])
        yaw1 = p0[3] + ((end[3] - p0[3] + math.pi) % (2 * math.pi) - math.pi)
        end = (end[0], end[1], end[2], yaw1)
        dur = cmd.duration_s or tr.min_jerk_duration_s(p0, end, s.join_speed_mps * 1.875)
        seg = tr.Segment(start=p0, end=end, duration_s=dur)
        peak = 1.875 * math.dist(p0[:3], end[:3]) / dur
        if peak > s.max_speed_mps:
            return self.refuse("goto", f"peak speed {peak:.2f} m/s exceeds "
                                       f"safety.max_speed_mps {s.max_speed_mps:g}", "duration_s")
        self._start(seg, self._t_s)
        self._go(Mode.TRACKING, f"goto ({end[0]:g}, {end[1]:g}, {end[2]:g})")
        return reply(self.mode.value, duration_s=round(dur, 3))

    def trajectory(self, traj) -> dict:
        """``trajectory``: HOLD/TRACKING → TRACKING along ``traj`` (built and checked by
        :func:`build_trajectory` and :func:`check_reference`), joined from the vehicle by
        a smooth segment when it starts elsewhere."""
        if (no := self._stopping_refusal("trajectory")) is not None:
            return no
        m, s = self.mode, self.safety
        if m not in (Mode.HOLD, Mode.TRACKING):
            return self.refuse("trajectory", "only HOLD or TRACKING accept trajectory "
                                             f"(mode is {m.value})")
        p0 = self._pose()
        kind = getattr(traj, "kind", None)
        what = getattr(traj, "kind", "?")
        # Fly the path easing in from rest and out to rest (same geometry, time-warped):
        # no velocity step at the start nor a dead stop at the end (the reference paths of
        # docs/design.md §4 start at speed; a step of 0.45 m/s costs ≈ 25 cm of tracking
        # error).
        traj = tr.eased(traj)
        ramps = ([round(traj.ramp_in_s, 3), round(traj.ramp_out_s, 3)]
                 if isinstance(traj, tr.Eased) else [0.0, 0.0])
        start = traj.start_pose()
        dist = math.dist(p0[:3], start[:3])
        joined = False
        if dist > s.max_join_distance_m:
            return self.refuse("trajectory", f"trajectory starts {dist:.2f} m from the vehicle "
                                             f"(limit safety.max_join_distance_m "
                                             f"{s.max_join_distance_m:g})")
        if dist > s.join_tolerance_m or abs(_wrap(start[3] - p0[3])) > 0.1:
            traj = tr.join(p0, traj, speed_mps=s.join_speed_mps * 1.875)
            joined = True
        self._start(traj, self._t_s)
        self._go(Mode.TRACKING, f"trajectory {what}"
                                + (f" (joining segment {dist:.2f} m first)" if joined else ""))
        return reply(self.mode.value, kind=kind, join_distance_m=round(dist, 3), joined=joined,
                     ease_s=ramps, duration_s=round(float(traj.duration_s), 3))

    def kill(self) -> dict:
        """``kill``: KILLED (motors off) from any state, at once."""
        prev = self.mode.value
        if self.mode != Mode.KILLED:
            self._go(Mode.KILLED, "kill command")
        return {**reply(self.mode.value), "from": prev}

    def shutdown(self, why: str) -> dict:
        """The service is asked to stop: land a flying vehicle first (docs/lab-guide.md,
        "Stopping the service"). FAILSAFE and LANDING go on as they are (their timers are
        not touched); ARMED disarms; on the ground nothing is left to do."""
        why = str(why)
        first = self.stopping is None
        self.stopping = why
        m = self.mode
        if m in (Mode.TAKEOFF, Mode.HOLD, Mode.TRACKING):
            self._begin_landing(self._t_s)
            self._go(Mode.LANDING, f"service stopping ({why}): landing before exit")
        elif m == Mode.ARMED:
            self._go(Mode.DISARMED, f"service stopping ({why}): disarmed on the ground")
        elif first:
            what = "exiting" if m in (Mode.DISARMED, Mode.KILLED) else f"{m.value} goes on"
            self.on_event(event(self._t_s, m.value, m.value,
                                f"service stopping ({why}): {what}"))
        return reply(self.mode.value, landing=self.mode in (Mode.LANDING, Mode.FAILSAFE))

    def setpoint(self, sp: Setpoint, t_s: float, wall_s: float, x: np.ndarray) -> dict | None:
        """Accept a streamed setpoint (HOLD or setpoint-TRACKING only).

        Returns
        -------
        dict or None
            None when accepted; an error reply otherwise.
        """
        self._t_s, self._wall_s = t_s, wall_s
        self._set_x(x)
        m = self.mode
        if self.stopping is not None:
            return error(f"service stopping ({self.stopping})")
        if m not in (Mode.HOLD, Mode.TRACKING) or (m == Mode.TRACKING and self._traj is not None):
            what = "flying a trajectory; send stop first" if m == Mode.TRACKING else \
                f"setpoints need HOLD or TRACKING (mode is {m.value})"
            return error(what)
        p = (sp.x_m, sp.y_m, sp.z_m)
        why = _in_box(p, self.safety)
        if why:
            return error(f"setpoint outside the geofence: {why}",
                         {"x": "x_m", "y": "y_m", "z": "z_m"}[why[0]])
        s = self.safety
        speed = math.sqrt(sp.vx_mps ** 2 + sp.vy_mps ** 2 + sp.vz_mps ** 2)
        if speed > s.max_speed_mps:
            return error(f"setpoint velocity {speed:.2f} m/s exceeds "
                         f"safety.max_speed_mps {s.max_speed_mps:g}", "vx_mps")
        ref = self._setpoint[:3] if self._setpoint is not None else self._hold[:3]
        jump = math.dist(p, ref)
        if jump > s.max_setpoint_jump_m:
            return error(f"setpoint jumps {jump:.2f} m from the current reference (limit "
                         f"safety.max_setpoint_jump_m {s.max_setpoint_jump_m:g}): stream a "
                         "continuous path, or use goto for a large move")
        dist = math.dist(p, self._pose()[:3])
        if dist > self.safety.max_join_distance_m:
            return error(f"setpoint {dist:.2f} m from the vehicle (limit "
                         f"safety.max_join_distance_m {self.safety.max_join_distance_m:g})")
        yaw = self._pose()[3] + _wrap(sp.yaw_rad - self._pose()[3])
        self._setpoint = [sp.x_m, sp.y_m, sp.z_m, yaw, sp.vx_mps, sp.vy_mps, sp.vz_mps,
                          sp.yaw_rate_radps]
        if m == Mode.HOLD:
            self._go(Mode.TRACKING, "setpoint stream")
        return None

    # -- the periodic step -----------------------------------------------------------------
    def _begin_landing(self, t_s: float) -> float:
        p0 = self._pose()
        start = (p0[0], p0[1], min(p0[2], 0.0), p0[3])
        end = (p0[0], p0[1], LAND_BELOW_M, p0[3])
        dur = tr.min_jerk_duration_s(start, end, self.safety.landing_speed_mps * 1.875)
        self._start(tr.Segment(start=start, end=end, duration_s=dur), t_s)
        return dur

    def tick(self, t_s: float, wall_s: float, x: np.ndarray, obs_age_s: float,
             setpoint_age_s: float = math.inf, estimate_age_s: float = math.inf) -> None:
        """Run the safety rules and mode progression for one period.

        Parameters
        ----------
        t_s : float
            Vehicle time (s).
        wall_s : float
            Wall time (s, monotonic) for the link and failsafe timers.
        x : ndarray, shape (12,)
            Newest state estimate.
        obs_age_s : float
            Wall time since the newest observation arrived (s).
        setpoint_age_s : float
            Wall time since the newest streamed setpoint (s).
        estimate_age_s : float
            Wall time since a sample last updated the estimate ``x`` (s) — trusted or
            not: while the link is distrusted the estimate still moves, so FAILSAFE can
            see the touchdown.
        """
        self._t_s, self._wall_s = t_s, wall_s
        self._set_x(x)
        s = self.safety
        m = self.mode
        fresh = self.link_fresh(obs_age_s)
        landed = self._landed()
        self.freeze_integrator = (landed and m != Mode.TAKEOFF) or not fresh or \
            self.motors != MotorState.CONTROL
        if m in (Mode.DISARMED, Mode.KILLED):
            self._hold[:] = self._pose()
            return
        if not fresh:
            # samples that still arrive but are not trusted (the backend distrusts the
            # link) move the estimate, not the link's age: say which
            estimated = estimate_age_s <= s.link_timeout_s
            silent = "no trusted observation" if estimated else "no observation"
            if m == Mode.ARMED:
                self._go(Mode.DISARMED, f"link lost on the ground: {silent} for "
                                        f"{obs_age_s:.2f} s")
            elif m != Mode.FAILSAFE:
                self._failsafe_wall, self._failsafe_t = wall_s, t_s
                self._failsafe_lands = s.on_link_loss == "land"
                if self._failsafe_lands:
                    self._begin_landing(t_s)
                else:
                    self._set_hold(self.reference_pose())
                self._go(Mode.FAILSAFE, f"{silent} for {obs_age_s:.2f} s "
                                        f"(link_timeout_s {s.link_timeout_s:g}); "
                                        f"{s.on_link_loss}")
            elif self._failsafe_lands and estimated and self._landed_now(t_s):
                # an estimate is still there (distrusted link): disarm on touchdown
                self._go(Mode.DISARMED, "landed (FAILSAFE)")
            elif self._backstop_over(t_s, wall_s, estimated):
                # the backstop holds whatever the estimate does (it may drift, or the
                # vehicle may rest on something above the floor)
                what = "no touchdown seen" if estimated else "no estimate"
                self._go(Mode.DISARMED, f"{what} {s.failsafe_backstop_s:.1f} s after "
                                        "FAILSAFE (the landing from the ceiling takes "
                                        f"{s.landing_time_s():.1f} s): motors off")
            return
        if m == Mode.ARMED:
            self._hold[:] = self._pose()
            return
        if m == Mode.FAILSAFE:
            # the disarm timer counts from the last fresh sample
            self._failsafe_wall, self._failsafe_t = wall_s, t_s
        # breaches (flying modes)
        breach = self._breach(self._xl)
        if breach is not None:
            if s.on_breach == "kill":
                self._go(Mode.KILLED, f"{breach}; kill")
                return
            descending = m == Mode.LANDING or (m == Mode.FAILSAFE and self._failsafe_lands)
            if not descending:
                self._begin_landing(t_s)
                self._go(Mode.LANDING, f"{breach}; land")
                return
        if m in (Mode.TAKEOFF, Mode.HOLD, Mode.TRACKING, Mode.FAILSAFE) and \
                _elapsed_us(t_s, self._armed_t) > s.max_flight_time_s * 1e6:
            self._begin_landing(t_s)
            self._go(Mode.LANDING, f"max flight time {s.max_flight_time_s:g} s reached")
            return
        dur = self._traj_dur
        traj_done = dur is not None and self._traj is not None and \
            _elapsed_us(t_s, self._t0) >= dur * 1e6
        if m == Mode.TAKEOFF and traj_done:
            end = self._traj_end_pose
            short_m = self._xl[2] - end[2]  # how far below its altitude (m)
            late = _elapsed_us(t_s, self._t0) >= (dur + TAKEOFF_LIFTOFF_GRACE_S) * 1e6
            if not landed and short_m <= TAKEOFF_REACHED_M:
                self._set_hold(end)
                self._go(Mode.HOLD, f"takeoff complete at z={end[2]:.2f} m")
            elif late and landed:
                self._go(Mode.DISARMED, f"take-off failed: still on the ground "
                                        f"{TAKEOFF_LIFTOFF_GRACE_S:g} s after the take-off "
                                        "reference ended (heavier than the gains' airframe "
                                        "can lift, or held down): motors off")
            elif late:
                self._set_hold(end)
                self._go(Mode.HOLD, f"takeoff ended {short_m:.2f} m below z={end[2]:.2f} m "
                                    f"({TAKEOFF_LIFTOFF_GRACE_S:g} s after its reference): "
                                    "holding there")
        elif m == Mode.TRACKING:
            if traj_done:
                end = self._traj_end_pose
                self._set_hold(end)
                self._go(Mode.HOLD, "trajectory complete; holding its end pose")
            elif self._setpoint is not None and setpoint_age_s > s.setpoint_timeout_s:
                self._set_hold(self._setpoint[:4])
                self._go(Mode.HOLD, f"setpoint stream timed out ({setpoint_age_s:.2f} s > "
                                    f"{s.setpoint_timeout_s:g} s)")
        elif m == Mode.LANDING or (m == Mode.FAILSAFE and self._failsafe_lands):
            if self._landed_now(t_s, traj_done):
                self._go(Mode.DISARMED, "landed")

    def _backstop_over(self, t_s: float, wall_s: float, estimated: bool) -> bool:
        """FAILSAFE's backstop (``failsafe_backstop_s``) has run out: on the vehicle's
        clock while an estimate still moves (``estimated``: a sample moved it within
        ``link_timeout_s``), on the wall clock when none does.

        The backstop is sized as a landing, and a landing takes vehicle time: a lockstep
        simulation slower than real time (a fleet on a loaded machine) lands in its own
        time, and a wall-clock backstop cut its motors in the air. With no estimate, the
        vehicle's clock may stand still (a silent lockstep link): then only the wall
        clock can end FAILSAFE. In real time the two clocks agree."""
        b = self.safety.failsafe_backstop_s
        if estimated:
            return _elapsed_us(t_s, self._failsafe_t) > b * 1e6
        return wall_s - self._failsafe_wall > b

    def _landed_now(self, t_s: float, traj_done: bool = False) -> bool:
        """On the ground for ``LANDED_SETTLE_S`` (vehicle time), or at the landing's end."""
        if self._landed():
            if self._landed_since is None:
                self._landed_since = t_s
            elif _elapsed_us(t_s, self._landed_since) >= LANDED_SETTLE_S * 1e6 or traj_done:
                return True
        else:
            self._landed_since = None
        return False

    # -- faults from outside the rules ----------------------------------------------------
    def fault_failsafe(self, t_s: float, reason: str) -> None:
        """The loop's ticks keep failing: a flying vehicle lands (FAILSAFE), one on the
        ground disarms."""
        m = self.mode
        if m == Mode.ARMED:
            self._go(Mode.DISARMED, f"loop fault on the ground: {reason}")
        elif m in _FLYING:
            self._failsafe_wall, self._failsafe_t = self._wall_s, t_s
            self._failsafe_lands = True  # whatever on_link_loss says: this FAILSAFE lands
            self._begin_landing(t_s)
            self._go(Mode.FAILSAFE, f"loop fault: {reason}; land")

    def fault_kill(self, reason: str) -> None:
        """Nothing can fly the vehicle any more: motors off."""
        if self.mode not in (Mode.DISARMED, Mode.KILLED):
            self._go(Mode.KILLED, f"loop fault persisted: {reason}; motors off")

    def recorder_failed(self, t_s: float, reason: str, policy: str) -> None:
        """The flight recorder failed mid-flight: ``policy`` (``recorder.on_failure``)
        ``continue`` (an event), ``land`` or ``kill``."""
        m = self.mode
        msg = f"flight recorder failed: {reason}"
        if policy == "kill" and m not in (Mode.DISARMED, Mode.KILLED):
            self._go(Mode.KILLED, f"{msg}; recorder.on_failure = kill")
        elif policy == "land" and m in _FLYING and m != Mode.LANDING:
            self._begin_landing(t_s)
            self._go(Mode.LANDING, f"{msg}; recorder.on_failure = land")
        elif policy == "land" and m == Mode.ARMED:
            self._go(Mode.DISARMED, f"{msg}; recorder.on_failure = land")
        else:
            self.on_event(event(t_s, m.value, m.value, f"{msg}; the flight goes on unrecorded "
                                                      f"(recorder.on_failure = {policy})"))

    def vehicle_restarted(self, t_s: float, reason: str) -> None:
        """The vehicle rebooted (battery swap): its motors are off, whatever we thought.

        Any mode but DISARMED ends in DISARMED (a flying vehicle that restarted has fallen;
        nothing is left to control); the reference holds the new pose.
        """
        self._t_s = t_s
        if self.mode != Mode.DISARMED:
            self._go(Mode.DISARMED, f"{reason}: its motors are off")
        self._armed_t = t_s
        self._battery_v = None  # a new battery, reported again within a second
        self._battery_warned = False

    def vehicle_cut(self, t_s: float, reason: str) -> None:
        """The vehicle's motors were cut outside our command (its watchdog after a stall of
        ours, a kill from another key holder, its battery): treat it as what happened.
        Anything but DISARMED ends in DISARMED — never a climb by itself once commands flow
        again; the disarmed commands that follow clear the vehicle's latch, and a fresh
        ``arm`` flies again."""
        self._t_s = t_s
        if self.mode != Mode.DISARMED:
            self._go(Mode.DISARMED, reason)

    def battery(self, t_s: float, voltage_v: float, load: float = 0.0) -> None:
        """A new battery voltage: below ``battery_warn_v`` an event (once, until it
        recovers), below ``battery_land_v`` a flying vehicle lands (``battery_refuse_arm_v``
        is an arm check, :meth:`battery_refusal`).

        Parameters
        ----------
        t_s : float
            Vehicle time (s).
        voltage_v : float
            Reported battery voltage (V).
        load : float
            Rotor power now relative to hover, ``(Σω² / Σω²_hover)^1.5`` (0 with the
            motors off): the thresholds compare ``voltage_v + battery_sag_v · load``.
        """
        s = self.safety
        v = float(voltage_v) + s.battery_sag_v * max(0.0, float(load))
        self._battery_v = v
        m = self.mode
        what = f"{voltage_v:.2f} V" + (f" ({v:.2f} V at rest)" if v != voltage_v else "")
        if v < s.battery_land_v and m in (Mode.TAKEOFF, Mode.HOLD, Mode.TRACKING):
            self._begin_landing(t_s)
            self._go(Mode.LANDING, f"battery low: {what} < safety.battery_land_v "
                                   f"{s.battery_land_v:g} V; land")
        elif v < s.battery_warn_v and not self._battery_warned:
            self._battery_warned = True
            self.on_event(event(t_s, m.value, m.value, f"battery low: {what} < "
                                f"safety.battery_warn_v {s.battery_warn_v:g} V", battery=True))
        elif v >= s.battery_warn_v + 0.05:
            self._battery_warned = False  # a fresh battery

    def battery_refusal(self) -> str | None:
        """Why ``arm`` is refused for the battery, or None (unknown voltage: no refusal).
        Compares the newest resting voltage (:meth:`battery`)."""
        v = self._battery_v
        lim = self.safety.battery_refuse_arm_v
        if v is not None and v < lim:
            return (f"battery {v:.2f} V below safety.battery_refuse_arm_v {lim:g} V: "
                    "charge or swap it")
        return None

    def _breach(self, x: list) -> str | None:
        s = self.safety
        why = _in_box(x, s)
        if why:
            return f"geofence breach: {why}"
        tilt = max(abs(x[3]), abs(x[4]))  # roll, pitch
        if tilt > s.max_tilt_rad:
            return f"tilt breach: {tilt:.2f} rad > max_tilt_rad {s.max_tilt_rad:g}"
        v = math.sqrt(x[6] * x[6] + x[7] * x[7] + x[8] * x[8])
        if v > s.max_speed_mps:
            return f"speed breach: {v:.2f} m/s > max_speed_mps {s.max_speed_mps:g}"
        return None

    def status(self) -> dict:
        """Mode, motors, reference summary (for ``status``)."""
        return {"mode": self.mode.value, "armed": self.armed, "motors": self.motors.name,
                "reference": self._traj.kind if self._traj is not None else
                ("setpoint" if self._setpoint is not None else "hold"),
                "hold": [round(v, 4) for v in self._hold], "stopping": self.stopping}


def _elapsed_us(t_s: float, since_s: float) -> int:
    """Vehicle time elapsed since ``since_s``, in whole microseconds (the plant's clock).

    Vehicle times are microsecond counts in seconds; a difference of two floats is off by
    roundoff that depends on where the flight started, so a duration compared in floats can
    end one tick earlier or later in one flight than in the same flight started elsewhere.
    """
    return round((t_s - since_s) * 1e6)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi

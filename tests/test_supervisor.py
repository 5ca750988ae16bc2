"""The safety supervisor as a pure state machine (no IO): every rule of issue 4.

A "perfect vehicle" follows the reference exactly (its state is the reference pose and
velocity, on or above the floor), so each test exercises the rules, not a controller.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.flight.commands import parse_payload
from bridge.flight.config import SafetyConfig
from bridge.flight.supervisor import Mode, MotorState, Supervisor, build_trajectory, check_reference
from spider_hil.airframe import ROLLING_SPIDER
from spider_hil.trajectories import Figure8

T = 0.005


class Rig:
    """Supervisor + a vehicle that flies its reference perfectly, with a vehicle clock."""

    def __init__(self, **safety):
        self.events: list[dict] = []
        self.safety = SafetyConfig(**safety)
        self.sup = Supervisor(self.safety, ROLLING_SPIDER.omega_sq_max, self.events.append)
        self.t = 0.0
        self.wall = 100.0
        self.x = np.zeros(12)
        self.ref = np.zeros(11)
        self.obs_age = 0.0
        self.est_age = math.inf  # wall time since a sample last moved the estimate
        self.wall_per_t = 1.0  # wall seconds per vehicle second (lockstep: any)

    def cmd(self, verb, payload=None, arg=None):
        model = arg if arg is not None else parse_payload(verb, payload)
        if verb == "trajectory" and arg is None:
            model = build_trajectory(model, float(self.x[2]))
        return self.sup.request(verb, model, self.t, self.wall, self.x,
                                self.obs_age <= self.safety.link_timeout_s)

    def step(self, n=1, follow=True, sp_age=math.inf):
        for _ in range(n):
            self.sup.tick(self.t, self.wall, self.x, self.obs_age, sp_age, self.est_age)
            self.sup.fill_ref(self.t, self.ref)
            if follow and self.sup.motors == MotorState.CONTROL:
                self.x[:3] = self.ref[:3]
                self.x[2] = min(self.x[2], 0.0)  # the floor
                self.x[5] = self.ref[3]
                self.x[6:9] = self.ref[4:7] if self.x[2] < 0 else 0.0
            self.t += T
            self.wall += T * self.wall_per_t

    def run_until(self, mode: Mode, max_s=200.0, **kw):
        n = int(max_s / T)
        for _ in range(n):
            if self.sup.mode == mode:
                return True
            self.step(**kw)
        return self.sup.mode == mode

    def fly_to_hold(self, alt=1.0):
        assert self.cmd("arm")["ok"]
        assert self.cmd("takeoff", {"altitude_m": alt})["ok"]
        assert self.run_until(Mode.HOLD)

    def transitions(self):
        return [(e["from"], e["to"]) for e in self.events if "rejected" not in e]


def test_nominal_flight_and_every_transition_is_an_event():
    r = Rig()
    assert r.sup.mode == Mode.DISARMED and not r.sup.armed
    r.fly_to_hold(1.5)
    assert r.x[2] == pytest.approx(-1.5, abs=1e-9)  # exact: perfect vehicle on the segment end
    res = r.cmd("trajectory", {"kind": "figure8", "ax_m": 1, "ay_m": 1, "period_s": 2,
                               "duration_s": 4 * math.pi})
    assert res["ok"] and r.sup.mode == Mode.TRACKING
    assert r.run_until(Mode.HOLD)
    assert r.cmd("land")["ok"]
    assert r.run_until(Mode.DISARMED)
    assert r.transitions() == [("DISARMED", "ARMED"), ("ARMED", "TAKEOFF"), ("TAKEOFF", "HOLD"),
                               ("HOLD", "TRACKING"), ("TRACKING", "HOLD"), ("HOLD", "LANDING"),
                               ("LANDING", "DISARMED")]
    assert all(e["reason"] for e in r.events)
    assert r.events[-1]["reason"] == "landed"


def test_armed_means_idle_motors_and_frozen_integrator():
    r = Rig(idle_omega_frac=0.2)
    r.cmd("arm")
    r.step()
    assert r.sup.motors == MotorState.IDLE and r.sup.freeze_integrator
    assert r.sup.idle_omega_sq == pytest.approx(0.04 * ROLLING_SPIDER.omega_sq_max)
    r.cmd("takeoff", {"altitude_m": 1})
    r.step()
    assert r.sup.motors == MotorState.CONTROL
    assert r.sup.pop_controller_reset() and not r.sup.pop_controller_reset()


@pytest.mark.parametrize("mode_setup", ["ARMED", "TAKEOFF", "HOLD", "TRACKING", "LANDING",
                                        "KILLED"])
def test_only_disarmed_accepts_arm_and_gain_swaps(mode_setup):
    r = Rig()
    assert r.sup.may_swap_gains()
    r.cmd("arm")
    if mode_setup != "ARMED":
        if mode_setup == "KILLED":
            r.cmd("kill")
        else:
            r.cmd("takeoff", {"altitude_m": 1})
            if mode_setup in ("HOLD", "TRACKING", "LANDING"):
                r.run_until(Mode.HOLD)
            if mode_setup == "TRACKING":
                r.cmd("goto", {"x_m": 1, "y_m": 0, "z_m": -1})
            if mode_setup == "LANDING":
                r.cmd("land")
    assert r.sup.mode.value == mode_setup
    res = r.cmd("arm")
    assert not res["ok"] and "only DISARMED accepts arm" in res["error"]
    assert not r.sup.may_swap_gains()
    assert r.sup.mode.value == mode_setup  # refusal changes nothing
    assert r.events[-1].get("rejected") == "arm"


def test_arm_refused_without_link_or_off_the_ground():
    r = Rig()
    r.obs_age = 1.0
    assert "link" in r.cmd("arm")["error"]
    r.obs_age = 0.0
    r.x[2] = -0.5
    assert "not on the ground" in r.cmd("arm")["error"]
    r.x[2] = 0.0
    r.x[0] = 7.0
    assert "outside the geofence" in r.cmd("arm")["error"]
    assert r.sup.mode == Mode.DISARMED


def test_trajectory_near_start_flies_directly():
    r = Rig()
    r.fly_to_hold(2.0)
    traj = Figure8(z_m=-2.0, yaw="fixed", yaw_rad=0.0, duration_s=10.0)
    res = r.cmd("trajectory", arg=traj)
    # Flown eased in from rest and out to rest: the duration grows by half of each ramp.
    ramp_in, ramp_out = res["ease_s"]
    assert ramp_in > 0 and ramp_out > 0
    assert res["ok"] and not res["joined"]
    assert res["duration_s"] == pytest.approx(10.0 + 0.5 * (ramp_in + ramp_out), abs=1e-3)


def test_trajectory_far_start_gets_a_smooth_joining_segment():
    r = Rig()
    r.fly_to_hold(1.0)
    traj = Figure8(x0_m=1.0, z_m=-2.0, yaw="fixed", duration_s=10.0)  # starts 1.41 m away
    res = r.cmd("trajectory", arg=traj)
    assert res["ok"] and res["joined"]
    assert res["join_distance_m"] == pytest.approx(math.sqrt(2), abs=1e-3)
    assert res["duration_s"] > 10.0
    # the reference is continuous at the start: no jump from where the vehicle is
    r.step(follow=False)
    assert np.allclose(r.ref[:3], [0.0, 0.0, -1.0], atol=1e-6)
    # it reaches the trajectory's start and flies it, then holds its end pose
    assert r.run_until(Mode.HOLD)
    assert np.allclose(r.x[:3], traj.end_pose()[:3], atol=1e-6)


def test_trajectory_too_far_is_refused_with_the_distance():
    r = Rig(max_join_distance_m=1.0)
    r.fly_to_hold(1.0)
    res = r.cmd("trajectory", arg=Figure8(x0_m=3.0, z_m=-1.0, duration_s=10.0))
    assert not res["ok"]
    assert "3.00 m" in res["error"] and "max_join_distance_m" in res["error"]
    assert r.sup.mode == Mode.HOLD


def test_trajectory_end_holds_its_end_pose():
    r = Rig()
    r.fly_to_hold(1.0)
    res = r.cmd("goto", {"x_m": 1.0, "y_m": -0.5, "z_m": -1.2, "yaw_rad": 0.3})
    assert res["ok"] and r.sup.mode == Mode.TRACKING
    assert r.run_until(Mode.HOLD)
    assert r.events[-1]["reason"].startswith("trajectory complete")
    r.step(10)
    assert np.allclose(r.ref[:4], [1.0, -0.5, -1.2, 0.3], atol=1e-9)
    assert np.allclose(r.ref[4:], 0.0)


@pytest.mark.parametrize("action", ["land", "hold"])
def test_link_loss_failsafe_then_disarm(action):
    r = Rig(link_timeout_s=0.2, failsafe_disarm_s=1.0, on_link_loss=action)
    r.fly_to_hold(1.0)
    r.obs_age = 0.1
    r.step(5)
    assert r.sup.mode == Mode.HOLD
    r.obs_age = 0.25
    t_fs = r.wall
    r.step(follow=False)
    assert r.sup.mode == Mode.FAILSAFE
    assert "no observation" in r.events[-1]["reason"]
    r.step(follow=False)
    if action == "hold":
        assert np.allclose(r.ref[:3], [0, 0, -1.0], atol=1e-9)  # the reference stopped
        assert np.allclose(r.ref[4:], 0.0)
    else:
        r.step(100, follow=False)
        assert r.ref[2] > -1.0  # descending
    # No estimate at all: the disarm timer is only a backstop, never shorter than a landing
    # from the geofence ceiling (4 m at 0.4 m/s: 10.675 s) + 1 s, whatever failsafe_disarm_s
    backstop = r.safety.failsafe_backstop_s
    assert backstop == pytest.approx((4.0 + 0.15) / 0.4 + 0.3 + 1.0)
    r.step(int((backstop - 0.3 - (r.wall - t_fs)) / T), follow=False)
    assert r.sup.mode == Mode.FAILSAFE
    r.step(int(0.5 / T), follow=False)
    assert r.sup.mode == Mode.DISARMED and not r.sup.armed
    assert "no estimate" in r.events[-1]["reason"]


def test_failsafe_with_an_estimate_disarms_on_the_ground_from_the_ceiling():
    """Link distrusted (no *trusted* sample) but the estimate still moves: FAILSAFE lands
    from the highest allowed altitude and disarms on touchdown — not in the air on a
    timer (the 2 s timer of before cut the motors 3.3 m up)."""
    r = Rig(link_timeout_s=0.2, failsafe_disarm_s=2.0, on_link_loss="land")
    r.fly_to_hold(1.0)
    ceiling = r.safety.ceiling_altitude_m
    assert r.cmd("goto", {"x_m": 0.0, "y_m": 0.0, "z_m": -ceiling, "yaw_rad": 0.0})["ok"]
    assert r.run_until(Mode.HOLD)
    assert r.x[2] == pytest.approx(-ceiling)
    r.obs_age, r.est_age = 0.5, 0.0
    r.step()
    assert r.sup.mode == Mode.FAILSAFE
    t_fs = r.wall
    z_at_disarm = None
    while r.sup.mode == Mode.FAILSAFE:
        r.step()
        if r.sup.mode == Mode.DISARMED:
            z_at_disarm = r.x[2]
        assert r.wall - t_fs < 30.0
    assert r.sup.mode == Mode.DISARMED
    assert r.events[-1]["reason"] == "landed (FAILSAFE)"
    assert z_at_disarm >= -r.safety.landed_z_m  # on the ground when the motors stopped
    assert r.wall - t_fs <= r.safety.landing_time_s() + 0.1  # as long as a landing takes
    assert r.wall - t_fs > 2.0  # not the 2 s timer


def test_vehicle_restart_ends_in_disarmed_and_fault_failsafe_lands():
    r = Rig()
    r.fly_to_hold(1.0)
    r.sup.fault_failsafe(r.t, "test fault")
    assert r.sup.mode == Mode.FAILSAFE and "loop fault" in r.events[-1]["reason"]
    r.sup.fault_kill("still failing")
    assert r.sup.mode == Mode.KILLED and not r.sup.armed
    r.sup.vehicle_restarted(0.0, "vehicle restarted (run 1)")
    assert r.sup.mode == Mode.DISARMED and "motors are off" in r.events[-1]["reason"]


def test_failsafe_land_with_link_back_lands_and_disarms():
    r = Rig(link_timeout_s=0.2, on_link_loss="land")
    r.fly_to_hold(1.0)
    r.obs_age = 0.5
    r.step()
    assert r.sup.mode == Mode.FAILSAFE
    r.obs_age = 0.0
    assert r.run_until(Mode.DISARMED, max_s=30)
    assert r.x[2] == 0.0 and r.events[-1]["reason"] == "landed"


def test_link_loss_on_the_ground_disarms():
    r = Rig(link_timeout_s=0.2)
    r.cmd("arm")
    r.obs_age = 0.3
    r.step()
    assert r.sup.mode == Mode.DISARMED


@pytest.mark.parametrize("on_breach,expect", [("land", Mode.LANDING), ("kill", Mode.KILLED)])
def test_geofence_breach(on_breach, expect):
    r = Rig(on_breach=on_breach, geofence_max_ned_m=(2.0, 2.0, 0.5))
    r.fly_to_hold(1.0)
    r.x[0] = 2.1  # blown outside the box
    r.step(follow=False)
    assert r.sup.mode == expect
    assert "geofence breach" in r.events[-1]["reason"] and "x=2.100" in r.events[-1]["reason"]
    if expect == Mode.KILLED:
        assert r.sup.motors == MotorState.OFF


@pytest.mark.parametrize("on_breach,expect", [("land", Mode.LANDING), ("kill", Mode.KILLED)])
def test_tilt_breach(on_breach, expect):
    r = Rig(on_breach=on_breach, max_tilt_rad=0.5)
    r.fly_to_hold(1.0)
    r.x[3] = 0.45
    r.step(follow=False)
    assert r.sup.mode == Mode.HOLD
    r.x[4] = -0.6
    r.step(follow=False)
    assert r.sup.mode == expect and "tilt breach" in r.events[-1]["reason"]


@pytest.mark.parametrize("where", ["DISARMED", "ARMED", "TAKEOFF", "HOLD", "TRACKING",
                                   "LANDING", "FAILSAFE"])
def test_kill_from_any_state_stops_motors_at_once(where):
    r = Rig(link_timeout_s=0.2)
    if where != "DISARMED":
        r.cmd("arm")
    if where in ("TAKEOFF", "HOLD", "TRACKING", "LANDING", "FAILSAFE"):
        r.cmd("takeoff", {"altitude_m": 1})
        r.step(10)
    if where in ("HOLD", "TRACKING", "LANDING", "FAILSAFE"):
        r.run_until(Mode.HOLD)
    if where == "TRACKING":
        r.cmd("goto", {"x_m": 1, "y_m": 1, "z_m": -1})
    if where == "LANDING":
        r.cmd("land")
    if where == "FAILSAFE":
        r.obs_age = 1.0
        r.step(follow=False)
    assert r.sup.mode.value == where
    res = r.cmd("kill")
    assert res["ok"] and r.sup.mode == Mode.KILLED and r.sup.motors == MotorState.OFF
    assert r.events[-1]["to"] == "KILLED" and r.events[-1]["reason"] == "kill command"
    # killed stays killed until disarmed; then it can fly again
    assert not r.cmd("takeoff", {"altitude_m": 1})["ok"]
    assert r.cmd("disarm")["ok"] and r.sup.mode == Mode.DISARMED


def test_landing_ends_disarmed_on_the_ground_only():
    r = Rig()
    r.fly_to_hold(1.0)
    r.cmd("land")
    r.step(int(1.0 / T))
    assert r.sup.mode == Mode.LANDING and r.x[2] < -0.1
    assert r.run_until(Mode.DISARMED, max_s=20)
    assert r.x[2] == 0.0 and r.sup.motors == MotorState.OFF


def test_disarm_refused_in_flight():
    r = Rig()
    r.fly_to_hold(1.0)
    res = r.cmd("disarm")
    assert not res["ok"] and "in flight" in res["error"]
    assert r.sup.mode == Mode.HOLD


def test_setpoint_stream_and_timeout_to_hold():
    r = Rig(setpoint_timeout_s=0.3)
    r.fly_to_hold(1.0)
    sp = parse_payload("setpoint", {"x_m": 0.2, "y_m": 0.1, "z_m": -1.1, "yaw_rad": 0.1})
    assert r.sup.setpoint(sp, r.t, r.wall, r.x) is None
    assert r.sup.mode == Mode.TRACKING
    r.step(10, sp_age=0.1)
    assert np.allclose(r.ref[:4], [0.2, 0.1, -1.1, 0.1])
    r.step(sp_age=0.31)
    assert r.sup.mode == Mode.HOLD and "setpoint stream timed out" in r.events[-1]["reason"]
    r.step()
    assert np.allclose(r.ref[:4], [0.2, 0.1, -1.1, 0.1])  # holds the last setpoint


def test_setpoint_refused_outside_geofence_or_while_on_trajectory():
    r = Rig()
    r.fly_to_hold(1.0)
    bad = parse_payload("setpoint", {"x_m": 0.0, "y_m": 0.0, "z_m": -4.5})
    err = r.sup.setpoint(bad, r.t, r.wall, r.x)
    assert err and "geofence" in err["error"] and err["field"] == "z_m"
    r.cmd("goto", {"x_m": 1, "y_m": 0, "z_m": -1})
    ok = parse_payload("setpoint", {"x_m": 0.0, "y_m": 0.0, "z_m": -1.0})
    err = r.sup.setpoint(ok, r.t, r.wall, r.x)
    assert err and "trajectory" in err["error"]


def test_setpoint_jumps_and_fast_feedforward_are_refused_streams_that_move_are_not():
    """A 3 m step setpoint was flown as a step (0.45 rad of tilt): now refused, as is a
    velocity feedforward above max_speed_mps; a stream that moves continuously flies."""
    r = Rig()
    r.fly_to_hold(1.0)
    step = parse_payload("setpoint", {"x_m": 3.0, "y_m": 0.0, "z_m": -1.0})
    err = r.sup.setpoint(step, r.t, r.wall, r.x)
    assert err and "jumps 3.00 m" in err["error"] and "max_setpoint_jump_m" in err["error"]
    assert r.sup.mode == Mode.HOLD
    fast = parse_payload("setpoint", {"x_m": 0.0, "y_m": 0.0, "z_m": -1.0, "vx_mps": 5.0})
    err = r.sup.setpoint(fast, r.t, r.wall, r.x)
    assert err and err["field"] == "vx_mps" and "max_speed_mps" in err["error"]
    # a ramp to 3 m in 5 cm steps: every one accepted, the reference follows
    for i in range(1, 61):
        sp = parse_payload("setpoint", {"x_m": 0.05 * i, "y_m": 0.0, "z_m": -1.0,
                                        "vx_mps": 2.5})
        assert r.sup.setpoint(sp, r.t, r.wall, r.x) is None, i
        r.step(sp_age=0.0)
    assert r.ref[0] == pytest.approx(3.0) and r.sup.mode == Mode.TRACKING


def test_goto_outside_geofence_refused_naming_the_field():
    r = Rig()
    r.fly_to_hold(1.0)
    res = r.cmd("goto", {"x_m": 9.0, "y_m": 0.0, "z_m": -1.0})
    assert not res["ok"] and res["field"] == "x_m" and "geofence" in res["error"]
    assert r.sup.mode == Mode.HOLD


def test_takeoff_above_limits_refused():
    r = Rig(max_altitude_m=2.0)
    r.cmd("arm")
    res = r.cmd("takeoff", {"altitude_m": 2.5})
    assert not res["ok"] and res["field"] == "altitude_m"
    assert r.sup.mode == Mode.ARMED


def test_check_reference_geofence_and_speed():
    s = SafetyConfig(geofence_min_ned_m=(-3, -3, -4), geofence_max_ned_m=(3, 3, 0.5),
                     max_speed_mps=2.0)
    check_reference(Figure8(z_m=-2, duration_s=20), s, "figure8")  # fits: no exception
    from bridge.flight.commands import CommandError

    with pytest.raises(CommandError) as ei:
        check_reference(Figure8(ax_m=4, z_m=-2, duration_s=20), s, "figure8")
    assert ei.value.field == "ax_m" and "geofence" in ei.value.error
    with pytest.raises(CommandError) as ei:
        check_reference(Figure8(period_s=0.5, z_m=-2, duration_s=20), s, "figure8")
    assert "peak speed" in ei.value.error


def test_max_flight_time_lands():
    r = Rig(max_flight_time_s=5.0)
    r.fly_to_hold(1.0)
    assert r.run_until(Mode.LANDING, max_s=10)
    assert "max flight time" in r.events[-1]["reason"]


def test_breach_during_failsafe_hold_lands():
    r = Rig(on_link_loss="hold", link_timeout_s=0.2, max_tilt_rad=0.5)
    r.fly_to_hold(1.0)
    r.obs_age = 0.3
    r.step(follow=False)
    assert r.sup.mode == Mode.FAILSAFE
    r.obs_age = 0.0  # the link is back, the vehicle is tilted too far
    r.x[3] = 0.6
    r.step(follow=False)
    assert r.sup.mode == Mode.LANDING and "tilt breach" in r.events[-1]["reason"]


def test_a_loop_fault_failsafe_lands_and_disarms_even_with_hold_on_link_loss():
    """(review) fault_failsafe always lands; its touchdown must end it, whatever
    on_link_loss says — it sat in FAILSAFE with motors under control after touchdown."""
    r = Rig(on_link_loss="hold")
    r.fly_to_hold(1.0)
    r.sup.fault_failsafe(r.t, "20 ticks in a row raised")
    assert r.sup.mode == Mode.FAILSAFE
    assert r.run_until(Mode.DISARMED, max_s=20)
    assert r.x[2] == 0.0 and r.events[-1]["reason"] == "landed"


@pytest.mark.parametrize("wall_per_t", [0.02, 1.0, 5.0])
def test_failsafe_backstop_holds_even_when_the_estimate_never_shows_a_touchdown(wall_per_t):
    """(review) A distrusted link with a drifting estimate (or a vehicle resting on a box)
    never reads as landed: the backstop timer still ends FAILSAFE, after
    ``failsafe_backstop_s`` of vehicle time, however fast a lockstep simulation runs."""
    r = Rig(link_timeout_s=0.2)
    r.wall_per_t = wall_per_t
    r.fly_to_hold(1.0)
    r.obs_age, r.est_age = 0.5, 0.0
    r.step()
    assert r.sup.mode == Mode.FAILSAFE
    t_fs = r.t
    r.x[2] = -0.3  # the estimate stays 30 cm up
    while r.sup.mode == Mode.FAILSAFE and r.t - t_fs < 60:
        r.step(follow=False)
    assert r.sup.mode == Mode.DISARMED
    assert r.t - t_fs == pytest.approx(r.safety.failsafe_backstop_s, abs=0.02)
    assert r.events[-1]["reason"].startswith("no touchdown seen")


@pytest.mark.parametrize("wall_per_t", [0.02, 1.0, 5.0])
def test_a_failsafe_landing_in_lockstep_ends_on_touchdown_whatever_the_speed(wall_per_t):
    """A distrusted link, an estimate that still moves, and a lockstep simulation 50×
    faster, as fast as, or 5× slower than real time (a fleet on a loaded machine): the
    FAILSAFE landing from the ceiling takes its own vehicle time and ends on touchdown. The
    backstop counted wall time once, and at 5× slower cut the motors in the air."""
    r = Rig(link_timeout_s=0.2)
    r.wall_per_t = wall_per_t
    r.fly_to_hold(r.safety.max_altitude_m)  # the highest take-off allowed
    r.obs_age, r.est_age = 0.5, 0.0
    t_fs = r.t
    assert r.run_until(Mode.DISARMED, max_s=60.0)
    assert r.events[-1]["reason"] == "landed (FAILSAFE)", r.events[-1]
    assert r.x[2] == 0.0
    assert r.t - t_fs < r.safety.failsafe_backstop_s  # it landed before the backstop


def test_with_no_estimate_the_failsafe_backstop_counts_wall_time():
    """No sample at all (a silent lockstep link: the vehicle's clock stands still): only
    the wall clock can end FAILSAFE, after ``failsafe_backstop_s``."""
    r = Rig(link_timeout_s=0.2)
    r.fly_to_hold(1.0)
    r.obs_age, r.est_age = 0.5, math.inf
    r.wall_per_t = 1.0
    r.step()
    assert r.sup.mode == Mode.FAILSAFE
    w_fs = r.wall
    r.x[2] = -0.3
    r.wall_per_t = 1e6  # vehicle time all but stopped: one tick is a long wall time
    t_fs = r.t
    for _ in range(int(r.safety.failsafe_backstop_s) + 2):
        r.step(follow=False)
        if r.sup.mode != Mode.FAILSAFE:
            break
    assert r.sup.mode == Mode.DISARMED
    assert r.events[-1]["reason"].startswith("no estimate")
    assert r.wall - w_fs > r.safety.failsafe_backstop_s
    assert r.t - t_fs < 0.1  # a few ticks of vehicle time

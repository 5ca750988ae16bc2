"""Reference trajectories (docs/design.md §4): analytic derivatives, continuous tangent yaw, the
scalar fast path, validation errors, and the composites used to join a trajectory."""

import json
import math

import numpy as np
import pytest

from spider_hil.conventions import Ref
from spider_hil.trajectories import (
    Chain,
    Figure8,
    Helix,
    Lemniscate,
    Segment,
    Shifted,
    Step,
    TrajectoryError,
    join,
    make_trajectory,
    parse_trajectory,
)

ALL = [
    Figure8(),
    Figure8(ax_m=1.0, ay_m=3.0, period_s=4.0, x0_m=1.0, y0_m=-2.0, z_m=-1.0),
    Figure8(yaw="fixed", yaw_rad=0.3),
    Helix(),
    Helix(ax_m=3.0, ay_m=1.5, period_s=6.0, az_mps=-0.2),
    Lemniscate(),
    Segment(start=(0, 0, 0, 0), end=(1.0, -2.0, -2.0, 1.0), duration_s=5.0),
    Step(x_m=1.0, y_m=2.0, z_m=-3.0, yaw_rad=0.5),
    Shifted(Figure8(), 3.0),
    join((3.0, -1.0, 0.0, 2.5), Lemniscate(duration_s=30.0)),
]


def _interior_times(tr):
    d = tr.duration_s or 130.0
    return np.linspace(0.013, d - 0.013, 2001)


@pytest.mark.parametrize("tr", ALL, ids=lambda t: t.kind)
def test_analytic_derivatives_match_central_differences(tr):
    t = _interior_times(tr)
    if isinstance(tr, Chain):  # skip the hand-over instant between pieces
        t = t[np.abs(t - tr._starts[-1]) > 0.01]
    h = 1e-5
    s, sp, sm = tr.sample(t), tr.sample(t + h), tr.sample(t - h)
    # central differences are O(h²) plus roundoff ~1e-16·|p|/h: 1e-6 is ample for |p| ≲ 20
    np.testing.assert_allclose(s.vel_mps, (sp.pos_m - sm.pos_m) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(s.acc_mps2, (sp.vel_mps - sm.vel_mps) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(s.yaw_rate_radps, (sp.yaw_rad - sm.yaw_rad) / (2 * h),
                               atol=1e-5)


@pytest.mark.parametrize("tr", ALL, ids=lambda t: t.kind)
def test_scalar_fast_path_equals_vectorised(tr):
    t = np.linspace(-3.0, (tr.duration_s or 100.0) + 5.0, 777)
    ref = tr.sample(t).as_ref()
    fast = np.array([tr.ref_list(float(v)) for v in t])
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-12)  # same formulas, roundoff only
    buf = np.full(11, np.nan)
    out = tr.fill_ref(1.25, buf)
    assert out is buf
    np.testing.assert_allclose(buf, tr.sample(1.25).as_ref(), atol=1e-12)


def test_sample_shapes_are_vectorised():
    s = Figure8().sample(np.zeros((3, 5)))
    assert s.pos_m.shape == (3, 5, 3) and s.yaw_rad.shape == (3, 5)
    s0 = Helix().sample(2.0)
    assert s0.pos_m.shape == (3,) and s0.yaw_rad.shape == ()


@pytest.mark.parametrize("tr", [Figure8(), Helix(), Lemniscate(ax_m=3, ay_m=1)],
                         ids=lambda t: t.kind)
def test_tangent_yaw_is_the_unwrapped_atan2(tr):
    t = np.linspace(0, 200.0 if tr.duration_s is None else tr.duration_s, 40001)
    s = tr.sample(t)
    # continuous: steps bounded by max|ψ̇|·dt (no 2π jumps)
    dt = t[1] - t[0]
    assert np.max(np.abs(np.diff(s.yaw_rad))) <= np.max(np.abs(s.yaw_rate_radps)) * dt * 1.01
    raw = np.arctan2(s.vel_mps[:, 1], s.vel_mps[:, 0])
    diff = np.mod(s.yaw_rad - raw + np.pi, 2 * np.pi) - np.pi
    assert np.max(np.abs(diff)) < 1e-12  # equal modulo 2π


def test_figure8_matches_the_thesis_formulas():
    f = Figure8()
    t = np.linspace(0, 2 * np.pi * 10, 1001)
    s = f.sample(t)
    np.testing.assert_allclose(s.pos_m[:, 0], 2 * np.sin(2 * t / 10), atol=1e-14)
    np.testing.assert_allclose(s.pos_m[:, 1], 2 * np.sin(t / 10), atol=1e-14)
    thesis = np.arctan2(2 * np.cos(t / 10), 2 * 2 * np.cos(2 * t / 10))
    d = np.mod(s.yaw_rad - thesis + np.pi, 2 * np.pi) - np.pi
    assert np.max(np.abs(d)) < 1e-12
    # winding number 0: one loop later the yaw is back where it started
    assert f.sample(f.loop_s).yaw_rad == pytest.approx(f.sample(0.0).yaw_rad, abs=1e-9)


def test_helix_and_lemniscate_climb_in_ned():
    h = Helix()
    assert h.sample(10.0).pos_m[2] == pytest.approx(-2.0 - 0.5 * 10.0)
    assert h.sample(10.0).vel_mps[2] == pytest.approx(-0.5)
    # about 2.2 turns in 70 s: yaw falls by 2·70/Tp rad
    assert h.sample(70.0).yaw_rad - h.sample(0.0).yaw_rad == pytest.approx(-14.0, abs=1e-9)
    assert Lemniscate().sample(70.0).pos_m[2] == pytest.approx(-37.0)


def test_segment_is_min_jerk_with_rest_at_both_ends():
    seg = Segment(start=(1, 2, 0, 0.5), end=(3, -1, -2, -1.0), duration_s=4.0)
    s = seg.sample(np.array([0.0, 4.0]))
    np.testing.assert_allclose(s.pos_m, [[1, 2, 0], [3, -1, -2]], atol=1e-14)
    np.testing.assert_allclose(s.yaw_rad, [0.5, -1.0], atol=1e-14)
    np.testing.assert_allclose(s.vel_mps, 0.0, atol=1e-14)
    np.testing.assert_allclose(s.acc_mps2, 0.0, atol=1e-12)
    mid = seg.sample(2.0)
    dist = math.dist((1, 2, 0), (3, -1, -2))
    assert np.linalg.norm(mid.vel_mps) == pytest.approx(1.875 * dist / 4.0, rel=1e-12)


def test_holds_start_before_and_end_after():
    seg = Segment(start=(0, 0, 0, 0), end=(1, 1, -1, 1), duration_s=2.0)
    assert seg.ref_list(-1.0) == [0.0, 0.0, 0.0, 0.0] + [0.0] * 7
    assert seg.ref_list(10.0)[:4] == pytest.approx([1, 1, -1, 1])
    assert seg.ref_list(10.0)[4:] == [0.0] * 7
    assert seg.end_pose() == pytest.approx((1, 1, -1, 1))
    assert Figure8().end_pose() is None
    # mutating a returned list must not change the trajectory
    r = seg.ref_list(10.0)
    r[0] = 99.0
    assert seg.ref_list(10.0)[0] == 1.0


def test_join_starts_at_the_current_pose_and_turns_the_short_way():
    target = Figure8()
    c = join((3.0, -1.0, 0.0, 3.0), target, speed_mps=0.5)
    assert c.ref_list(0.0)[:4] == pytest.approx([3.0, -1.0, 0.0, 3.0])
    d0 = c._starts[-1]
    hand = c.ref_list(d0 - 1e-9)
    start = target.start_pose()
    assert hand[:3] == pytest.approx(start[:3], abs=1e-6)
    # shortest turn from 3.0 rad to atan2(1, 2) ≈ 0.46 rad (not the long way round)
    assert abs(hand[3] - 3.0) <= math.pi
    assert math.cos(hand[3] - start[3]) == pytest.approx(1.0, abs=1e-9)
    # peak speed within the limit (1.875·mean for the quintic)
    s = c.sample(np.linspace(0, d0, 2001))
    assert np.max(np.linalg.norm(s.vel_mps, axis=-1)) <= 0.5 + 1e-9
    # after the hand-over the chain is the figure-8 in its own time
    np.testing.assert_allclose(c.ref_list(d0 + 7.0), target.ref_list(7.0), atol=1e-12)
    assert c.duration_s is None


def test_shifted_and_chain_durations():
    sh = Shifted(Helix(), 5.0)
    assert sh.duration_s == pytest.approx(75.0)
    np.testing.assert_allclose(sh.ref_list(12.0), Helix().ref_list(7.0))
    ch = Chain([Segment(start=(0, 0, 0, 0), end=(0, 0, -2, 0), duration_s=3.0), Step()])
    assert ch.duration_s is None
    ch2 = Chain([Segment(start=(0, 0, 0, 0), end=(0, 0, -2, 0), duration_s=3.0),
                 Lemniscate(duration_s=10.0)])
    assert ch2.duration_s == pytest.approx(13.0)


def test_json_round_trip_of_every_kind():
    for tr in ALL:
        again = parse_trajectory(json.loads(tr.model_dump_json()))
        assert again == tr
        np.testing.assert_allclose(again.ref_list(3.3), tr.ref_list(3.3))


@pytest.mark.parametrize(
    ("bad", "needle"),
    [
        ({"kind": "figure8", "period_s": -1}, "period_s"),
        ({"kind": "figure8", "ax_m": float("nan")}, "ax_m"),
        ({"kind": "figure8", "ax_m": "big"}, "ax_m"),
        ({"kind": "helix", "amplitude": 3}, "amplitude"),
        ({"kind": "figure8", "yaw": "sideways"}, "yaw"),
        ({"kind": "segment", "start": [0, 0, 0], "end": [1, 1, 1, 1], "duration_s": 1},
         "start"),
        ({"kind": "segment", "start": [0, 0, 0, 0], "end": [1, 1, 1, 1], "duration_s": 0},
         "duration_s"),
        ({"kind": "circle"}, "circle"),
        ({"x_m": 1}, "kind"),
        ({"kind": "chain", "parts": [{"kind": "figure8"}, {"kind": "step"}]}, "parts.0"),
    ],
)
def test_validation_errors_name_the_field(bad, needle):
    with pytest.raises(TrajectoryError, match=needle) as info:
        parse_trajectory(bad)
    assert isinstance(info.value, ValueError)


def test_models_are_frozen_and_strict():
    f = Figure8()
    with pytest.raises(Exception, match="frozen"):
        f.ax_m = 3.0
    with pytest.raises(TrajectoryError):
        parse_trajectory([1, 2])
    with pytest.raises(TrajectoryError, match="unknown trajectory"):
        make_trajectory("spiral")
    assert make_trajectory("figure8", ax_m=3.0, period_s=None).ax_m == 3.0
    assert make_trajectory("step").ref_list(0.0)[:4] == pytest.approx(
        [2.0, 2.0, -2.0, math.pi / 6])
    assert int(Ref.YAW_RATE) == 7

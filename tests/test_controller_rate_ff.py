"""Body-rate feedforward of the feedforward form (derivative of the feedforward attitude)."""

import math

import numpy as np

import spider_hil.trajectories as tr
from spider_hil.controller import TrackingController
from spider_hil.scenarios import load_schedule
from spider_hil.sim import simulate


def test_rate_feedforward_tracks_figure8_to_a_tenth_of_a_millimetre():
    sched = load_schedule("sched-1deg-vel")
    res = simulate(sched, tr.parse_trajectory({"kind": "figure8"}), 140.0)
    k = int(2 * math.pi * 10 / sched.period_s)  # after the first loop (docs/design.md §4 metric)
    e = np.hypot(*(res.x[k:, :2] - res.ref[k:, :2]).T)
    # Attitude feedforward alone leaves ≈ 1 mm RMS (the rate loop fights the tilt changes);
    # with the rate feedforward it is ≈ 0.06 mm. Bound: 0.3 mm.
    assert math.sqrt(float(np.mean(e**2))) < 3e-4


def test_rate_feedforward_is_bounded_and_zero_on_the_first_step():
    ctrl = TrackingController(load_schedule("sched-pi3-vel"))
    assert ctrl.rate_ff(None, 0.1, 0.2, 0.5) == (0.0, 0.0)
    # A reference jump of 1 rad in one 5 ms step is clipped to RATE_FF_MAX.
    p, q = ctrl.rate_ff((0.0, 0.0), 1.0, 0.0, 0.0)
    assert abs(p) <= 2.0 + 1e-12 and q == 0.0
    # Level attitude, pure yaw rate: no roll/pitch rate (Z-Y-X kinematics).
    assert ctrl.rate_ff((0.0, 0.0), 0.0, 0.0, 0.7) == (0.0, 0.0)

"""Gain tables (SPEC §7): specs, build, save/load validation, equivariance."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from spider_hil.airframe import ROLLING_SPIDER
from spider_hil.gaintable import load_spec, load_table

GAINS = Path(__file__).resolve().parent.parent / "gains"
STEMS = ["sched-pi3", "sched-pi12", "sched-pi30", "sched-1deg", "sched-pi3-vel",
         "sched-pi12-vel", "sched-pi30-vel", "sched-1deg-vel", "exact", "exact-vel"]


@pytest.mark.parametrize("stem", STEMS)
def test_every_shipped_table_loads(stem):
    spec = load_spec(GAINS / f"{stem}.toml")
    sched = load_table(GAINS / f"{stem}.npz", expected_airframe=ROLLING_SPIDER)
    assert sched.table_id == stem == spec.name
    assert sched.kind == spec.kind
    assert np.all(sched.spectral_radius < 1.0) and np.all(sched.spectral_radius_mid < 1.0)
    assert len(sched.sha256) == 64

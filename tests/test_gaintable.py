"""Gain tables (docs/gain-tables.md, docs/design.md §3): specs, build, save/load validation,
equivariance."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from spider_hil.airframe import ROLLING_SPIDER, Airframe
from spider_hil.design import design_tracking
from spider_hil.gaintable import (
    GainTableError,
    TableSpec,
    build_schedule,
    contents_sha256,
    equivariant_gains,
    interpolate_gains,
    load_spec,
    load_table,
    parse_spacing,
    save_table,
    write_npz,
    yaw_rotation,
    yaw_rotation_aug,
)
from spider_hil.model import jacobians
from spider_hil.presets import PRESETS
from spider_hil.schedule import GainSchedule

GAINS = Path(__file__).resolve().parent.parent / "gains"
STEMS = ["sched-pi3", "sched-pi12", "sched-pi30", "sched-1deg", "sched-pi3-vel",
         "sched-pi12-vel", "sched-pi30-vel", "sched-1deg-vel", "exact", "exact-vel"]
VEL = PRESETS["schedule-penalties"]


def _spec(**kw) -> TableSpec:
    base = dict(name="t", q_diag=VEL.q_diag, r_diag=VEL.r_diag, spacing="pi/3")
    base.update(kw)
    return TableSpec(**base)


@pytest.fixture(scope="module")
def small():
    spec = _spec()
    return spec, build_schedule(spec)


def _contents(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _rewrite(path: Path, contents: dict, rehash: bool = True) -> None:
    c = dict(contents)
    if rehash:
        c["sha256"] = np.array(contents_sha256(c))
    write_npz(path, c)


@pytest.fixture()
def saved(tmp_path, small):
    spec, sched = small
    path = tmp_path / "t.npz"
    save_table(path, sched, spec)
    return path


# ------------------------------------------------------------------ shipped tables

@pytest.mark.parametrize("stem", STEMS)
def test_every_shipped_table_loads(stem):
    spec = load_spec(GAINS / f"{stem}.toml")
    sched = load_table(GAINS / f"{stem}.npz", expected_airframe=ROLLING_SPIDER)
    assert isinstance(sched, GainSchedule)
    assert sched.table_id == stem == spec.name and sched.kind == spec.kind
    assert np.all(sched.spectral_radius < 1.0) and np.all(sched.spectral_radius_mid < 1.0)
    assert np.all(sched.delta1 > 0.3) and np.all(sched.delta2 > 0.5)
    assert sched.x_bar[0, 2] == -2.0 and sched.period_s == 0.005
    want_n = {"pi3": 6, "pi12": 24, "pi30": 60, "1deg": 360}
    if spec.kind == "grid":
        assert sched.n_points == want_n[stem.split("-")[1]]


def test_rebuilding_a_shipped_spec_reproduces_the_committed_table():
    spec = load_spec(GAINS / "sched-pi12-vel.toml")
    fresh = build_schedule(spec)
    shipped = load_table(GAINS / "sched-pi12-vel.npz")
    for key in ("K1", "K2", "x_bar", "u_bar", "spectral_radius", "delta1", "delta2",
                "psi_grid_rad", "spectral_radius_mid"):
        a, b = getattr(fresh, key), getattr(shipped, key)
        # tolerance: floating-point differences between machines/BLAS builds only
        assert np.allclose(a, b, rtol=1e-7, atol=1e-9 * np.max(np.abs(b))), key
    assert shipped.spec == spec


# ------------------------------------------------------------------ round trip

def test_save_load_round_trip_is_exact_and_deterministic(tmp_path, small):
    spec, sched = small
    p1, p2 = tmp_path / "a.npz", tmp_path / "b.npz"
    h1 = save_table(p1, sched, spec)
    h2 = save_table(p2, sched, spec)
    assert h1 == h2 and p1.read_bytes() == p2.read_bytes()
    back = load_table(p1, expected_airframe=ROLLING_SPIDER)
    assert back.sha256 == h1 and back.spec == spec
    for key in ("K1", "K2", "x_bar", "u_bar", "delta1", "delta2", "spectral_radius"):
        assert np.array_equal(getattr(back, key), getattr(sched, key))


def test_grid_designs_match_direct_designs(small):
    spec, sched = small
    for i in (0, 4):
        d = design_tracking(sched.psi_grid_rad[i], spec.q_diag, spec.r_diag,
                            position_ned_m=(0.0, 0.0, -2.0))
        assert np.allclose(sched.K1[i], d.K1, rtol=1e-9, atol=1e-6)  # warm vs cold solve
        assert np.allclose(sched.K2[i], d.K2, rtol=1e-9, atol=1e-6)
        assert np.array_equal(sched.x_bar[i], d.x_bar)


# ------------------------------------------------------------------ refusals

def test_refuses_wrong_format_version(saved):
    c = _contents(saved)
    c["format_version"] = np.array(2, dtype=np.int64)
    _rewrite(saved, c)
    with pytest.raises(GainTableError, match="format version"):
        load_table(saved)


def test_refuses_checksum_mismatch(saved):
    c = _contents(saved)
    c["K1"] = c["K1"].copy()
    c["K1"][2, 0, 0] *= 1.0001
    _rewrite(saved, c, rehash=False)
    with pytest.raises(GainTableError, match="checksum mismatch"):
        load_table(saved)


def test_refuses_flipped_byte(saved):
    raw = bytearray(saved.read_bytes())
    i = raw.index(b"K2.npy") + 400  # inside K2's data
    raw[i] ^= 0x01
    saved.write_bytes(bytes(raw))
    with pytest.raises(GainTableError, match="checksum|not a gain table"):
        load_table(saved)


def test_refuses_airframe_mismatch(saved):
    with pytest.raises(GainTableError, match="airframe mismatch.*mass_kg"):
        load_table(saved, expected_airframe=Airframe(mass_kg=0.07))
    load_table(saved, expected_airframe=Airframe())  # equal airframe accepted


def _drop_point(c: dict, i: int) -> dict:
    c = dict(c)
    for k in ("psi_grid_rad", "K1", "K2", "x_bar", "spectral_radius", "spectral_radius_mid",
              "delta1", "delta2"):
        c[k] = np.delete(c[k], i, axis=0)
    return c


def test_refuses_gaps_in_yaw_coverage(saved):
    c = _drop_point(_contents(saved), 3)
    _rewrite(saved, c)
    with pytest.raises(GainTableError, match="gaps in yaw coverage"):
        load_table(saved)


def test_refuses_grid_not_starting_at_zero(saved):
    c = _contents(saved)
    c["psi_grid_rad"] = c["psi_grid_rad"] + 0.1
    _rewrite(saved, c)
    with pytest.raises(GainTableError, match="gaps in yaw coverage.*starts"):
        load_table(saved)


def test_refuses_unstable_grid_point(saved):
    c = _contents(saved)
    c["K1"] = c["K1"].copy()
    c["K1"][1] *= -1.0
    _rewrite(saved, c)
    with pytest.raises(GainTableError, match="unstable closed loop at grid point 1"):
        load_table(saved)


def test_refuses_unstable_midpoint(tmp_path):
    # Two designs (0 and π), each stable at its own yaw; the x/y gains of the second are
    # raised by half, so at ψ = π/2 the interpolated x/y feedback is −¼ of a design's:
    # positive feedback, unstable, while both grid points stay stable.
    spec = _spec(spacing="pi/1")
    sched = build_schedule(spec)
    path = tmp_path / "two.npz"
    save_table(path, sched, spec)
    c = _contents(path)
    for key, cols in (("K1", (0, 1, 6, 7)), ("K2", (0, 1))):
        c[key] = c[key].copy()
        c[key][1][:, list(cols)] *= 1.5
    _rewrite(path, c)
    with pytest.raises(GainTableError, match="unstable closed loop at midpoint"):
        load_table(path)


@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_refuses_nan_and_inf(saved, value):
    c = _contents(saved)
    c["K2"] = c["K2"].copy()
    c["K2"][0, 1, 1] = value
    _rewrite(saved, c)
    with pytest.raises(GainTableError, match="K2 has NaN or infinite"):
        load_table(saved)


def test_refuses_wrong_shapes(saved):
    c = _contents(saved)
    c["K2"] = c["K2"][:, :, :3]
    _rewrite(saved, c)
    with pytest.raises(GainTableError, match="wrong shape: K2 has shape"):
        load_table(saved)


def test_refuses_missing_keys(saved):
    c = _contents(saved)
    del c["delta1"]
    _rewrite(saved, c)
    with pytest.raises(GainTableError, match="missing keys: delta1"):
        load_table(saved)


def test_refuses_files_that_are_not_tables(tmp_path):
    txt = tmp_path / "x.npz"
    txt.write_text("hello, not a zip\n")
    with pytest.raises(GainTableError, match="not a gain table"):
        load_table(txt)
    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(GainTableError, match="not a spider-hil gain table"):
        load_table(other)
    with pytest.raises(GainTableError, match="no such file"):
        load_table(tmp_path / "missing.npz")


class _Boom:
    """Unpickling this would create a file: proof that loading runs no code."""

    marker: Path

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_refuses_pickled_objects_without_running_them(saved, tmp_path):
    import io
    import zipfile

    marker = tmp_path / "pwned"
    boom = _Boom()
    boom.marker = marker
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.array([boom], dtype=object), allow_pickle=True)
    with zipfile.ZipFile(saved) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    members["kind.npy"] = buf.getvalue()
    with zipfile.ZipFile(saved, "w") as zf:
        for n, data in members.items():
            zf.writestr(n, data)
    with pytest.raises(GainTableError, match="pickle"):
        load_table(saved)
    assert not marker.exists()


def test_refuses_bad_equivariant_table(saved):
    c = _contents(saved)
    c["kind"] = np.array("equivariant")
    _rewrite(saved, c)
    with pytest.raises(GainTableError, match="exactly one design"):
        load_table(saved)


# ------------------------------------------------------------------ specs

def test_spacing_formats():
    assert parse_spacing("pi/3") == (pytest.approx(math.pi / 3), 6)
    assert parse_spacing("2pi/7")[1] == 7
    assert parse_spacing("1deg") == (pytest.approx(math.radians(1)), 360)
    assert parse_spacing("7.5deg")[1] == 48
    for bad in ("7deg", "pi/0", "0deg", "pi", "3", "pi/2.5"):
        with pytest.raises(ValueError):
            parse_spacing(bad)


def test_spec_errors_name_the_field(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('kind = "grid"\nspacing = "7deg"\nq_diag = [1.0]\nr_diag = [1, 1, 1, 1]\n'
                 'colour = "red"\n')
    with pytest.raises(GainTableError) as ei:
        load_spec(f)
    msg = str(ei.value)
    assert "spacing" in msg and "q_diag" in msg and "colour" in msg
    f.write_text("q_diag = [\n")
    with pytest.raises(GainTableError, match="not valid TOML"):
        load_spec(f)
    f.write_text(f"kind = 'grid'\nspacing = 'pi/3'\nq_diag = {list(VEL.q_diag)}\n"
                 f"r_diag = {list(VEL.r_diag)}\n[airframe]\nmass_kg = 0.07\n")
    spec = load_spec(f)
    assert spec.name == "bad" and spec.airframe.mass_kg == 0.07
    with pytest.raises(GainTableError, match="ixx"):
        f.write_text(f.read_text() + "ixx_kgm2 = -1\n")
        load_spec(f)


def test_equivariant_spec_requires_equal_xy_weights():
    q = list(VEL.q_diag)
    q[13] = 2e6
    with pytest.raises(ValueError, match="equal x/y weights.*∫x/∫y"):
        TableSpec(name="e", kind="equivariant", q_diag=q, r_diag=VEL.r_diag)
    q = list(VEL.q_diag)
    q[7] = 1.0
    with pytest.raises(ValueError, match="ẋ/ẏ"):
        TableSpec(name="e", kind="equivariant", q_diag=q, r_diag=VEL.r_diag)
    with pytest.raises(ValueError, match="no spacing"):
        TableSpec(name="e", kind="equivariant", q_diag=VEL.q_diag, r_diag=VEL.r_diag,
                  spacing="pi/3")
    with pytest.raises(ValueError, match="needs a spacing"):
        TableSpec(name="g", q_diag=VEL.q_diag, r_diag=VEL.r_diag)


# ------------------------------------------------------------------ equivariance

def test_jacobians_rotate_with_yaw():
    a0, b0 = jacobians(0.0)
    for psi in (0.4, 2.0, -2.9):
        a, b = jacobians(psi)
        t = yaw_rotation(psi)
        assert np.allclose(t @ a0 @ np.linalg.inv(t), a, atol=1e-12)  # roundoff
        assert np.allclose(t @ b0, b, atol=0)  # exact: B has no rotated rows
    assert np.allclose(yaw_rotation_aug(0.3)[:12, :12], yaw_rotation(0.3))  # same formula


@pytest.mark.parametrize("stem,preset", [("exact", "schedule"),
                                         ("exact-vel", "schedule-penalties")])
def test_equivariant_gains_equal_direct_designs(stem, preset):
    sched = load_table(GAINS / f"{stem}.npz")
    pr = PRESETS[preset]
    for psi in (0.3, math.pi / 6, 2.5, -1.2, 4.0):
        k1, k2, xb = equivariant_gains(sched, psi)
        d = design_tracking(psi, pr.Q, pr.R, position_ned_m=(0.0, 0.0, -2.0))
        k = np.hstack([k1, k2])
        # state tolerance: relative 1e-8 of the gain norm (designs are solved to ~1e-15)
        assert np.linalg.norm(k - d.K) / np.linalg.norm(d.K) < 1e-8
        assert np.allclose(xb, d.x_bar, atol=1e-12)  # roundoff of one rotation
        # and the formula K(ψ) = K(0) T(ψ)⁻¹ itself
        k0 = np.hstack([sched.K1[0], sched.K2[0]])
        assert np.allclose(k0 @ np.linalg.inv(yaw_rotation_aug(psi)), k, rtol=1e-12,
                           atol=1e-9)


def test_grid_tables_agree_with_the_exact_schedule_at_grid_points():
    grid = load_table(GAINS / "sched-pi12-vel.npz")
    exact = load_table(GAINS / "exact-vel.npz")
    for i in range(0, grid.n_points, 5):
        k1, k2, xb = equivariant_gains(exact, grid.psi_grid_rad[i])
        assert np.allclose(k1, grid.K1[i], rtol=1e-8, atol=1e-6)  # both solved to ~1e-15
        assert np.allclose(k2, grid.K2[i], rtol=1e-8, atol=1e-6)
        assert np.allclose(xb, grid.x_bar[i], atol=1e-12)  # roundoff of one rotation


def test_interpolation_wraps_around():
    grid = load_table(GAINS / "sched-pi3.npz")
    n = grid.n_points
    # just below 2π: between the last point and point 0 (default allclose: roundoff only)
    s = 2 * math.pi - 0.25 * grid.spacing_rad
    k1, _ = interpolate_gains(grid, s)
    assert np.allclose(k1, 0.25 * grid.K1[n - 1] + 0.75 * grid.K1[0])
    assert np.allclose(interpolate_gains(grid, s + 4 * math.pi)[0], k1)
    assert np.allclose(interpolate_gains(grid, s - 2 * math.pi)[0], k1)
    assert np.allclose(interpolate_gains(grid, 2 * grid.spacing_rad)[0], grid.K1[2])


def test_equivariance_holds_with_unequal_inertias(tmp_path):
    # Unequal inertias do not break equivariance (B is rotation-invariant).
    af = Airframe(ixx_kgm2=0.05e-3)
    spec = TableSpec(name="e", kind="equivariant", q_diag=VEL.q_diag, r_diag=VEL.r_diag,
                     airframe=af)
    sched = build_schedule(spec)
    k1, k2, _ = equivariant_gains(sched, 1.1)
    d = design_tracking(1.1, VEL.Q, VEL.R, af, position_ned_m=(0.0, 0.0, -2.0))
    # relative 1e-8: both designs are solved to ~1e-15
    assert np.linalg.norm(np.hstack([k1, k2]) - d.K) / np.linalg.norm(d.K) < 1e-8
    path = tmp_path / "e.npz"
    save_table(path, sched, spec)
    assert load_table(path, expected_airframe=af).airframe == af

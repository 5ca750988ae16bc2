"""The flight-file format of docs/flight-files.md, held by a golden file checked in
(``tests/data/golden.flight``, made by ``tests/golden_flight.py``): the reader must read it,
and the writer, given the same clock, pid and rows, must reproduce its records byte for byte
and its header fields by value. A format change bumps ``FORMAT_VERSION`` and regenerates the
golden file in the same commit; the previous format's golden file stays checked in
(``tests/data/golden-v2.flight``, written by the format-2 writer) and must still be read."""

from __future__ import annotations

import io
import json
import math

import golden_flight as G
import numpy as np

from bridge.flight.recorder import FORMAT_VERSION, MAGIC, RECORD_DTYPE, read_flight
from bridge.tools.log import export_csv

#: docs/flight-files.md, "Columns of spider-hil log export": the CSV columns in order.
_STATE = ["x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz", "p", "q", "r"]
CSV_COLUMNS = (["t_s", "wall_s", "obs_t_s"] + [f"obs_{n}" for n in _STATE]
               + [f"est_{n}" for n in _STATE]
               + ["ref_x", "ref_y", "ref_z", "ref_yaw", "ref_vx", "ref_vy", "ref_vz",
                  "ref_yaw_rate", "ref_ax", "ref_ay", "ref_az"]
               + [f"u{i}_omega_sq_rad2ps2" for i in range(1, 5)]
               + ["period_err_us", "compute_us", "mode", "fresh", "saturated", "battery_v"]
               + ["imu_ax_mps2", "imu_ay_mps2", "imu_az_mps2",
                  "imu_p_radps", "imu_q_radps", "imu_r_radps"])
#: The format-2 golden file (196-byte records, no IMU), as the format-2 writer wrote it.
GOLDEN_V2 = G.GOLDEN.with_name("golden-v2.flight")


def _nan_or(v) -> np.ndarray:
    return np.full(3, np.nan, np.float32) if v is None else np.float32(v)


def _split(data: bytes) -> tuple[dict, bytes]:
    assert data[:8] == MAGIC
    hl = int.from_bytes(data[8:12], "little")
    return json.loads(data[12:12 + hl]), data[12 + hl:]


def test_the_reader_reads_the_golden_file():
    f = read_flight(G.GOLDEN)
    h = f.header
    assert h["format"] == FORMAT_VERSION == 3 and h["record_size"] == 220
    assert h["vehicle"] == "golden" and h["started_utc"] == "20261218T010203Z"
    assert h["gains"]["id"] == "golden" and h["backend"] == "sim+udp://golden"
    assert f.rows.size == G.N_ROWS and f.torn_bytes == 0
    for row, args in zip(f.rows, G.rows(), strict=True):
        t, wall, obs_t, fresh, obs, x, ref, u, mode, err_ns, cpu_ns, sat, batt, acc, gyro = args
        assert row["t_s"] == t and row["wall_s"] == wall and row["obs_t_s"] == obs_t
        # float32 columns: the generator's values are exact in float32
        np.testing.assert_array_equal(row["x_est"], np.float32(x))
        np.testing.assert_array_equal(row["x_obs"], np.float32(obs))
        np.testing.assert_array_equal(row["ref"], np.float32(ref))
        np.testing.assert_array_equal(row["u"], np.float32(u))
        assert row["period_err_us"] == err_ns * 1e-3 and row["compute_us"] == cpu_ns * 1e-3
        assert row["mode"] == mode and row["flags"] == (1 if fresh else 0) | (2 if sat else 0)
        assert (math.isnan(row["battery_v"]) and math.isnan(batt)) or row["battery_v"] == batt
        np.testing.assert_array_equal(row["imu_acc"], _nan_or(acc))
        np.testing.assert_array_equal(row["imu_gyro"], _nan_or(gyro))


def test_the_writer_reproduces_the_golden_file(tmp_path):
    path = G.write(tmp_path)
    assert path.name == f"golden-20261218T010203Z-{G.PID}-1.flight"  # name: vehicle, UTC, pid
    got_h, got_body = _split(path.read_bytes())
    want_h, want_body = _split(G.GOLDEN.read_bytes())
    assert got_body == want_body                  # the records, byte for byte
    assert got_h == want_h                        # every header field, by value
    assert got_h["dtype"] == [list(d) if len(d) == 2 else [d[0], d[1], list(d[2])]
                              for d in RECORD_DTYPE.descr]
    assert len(got_body) == G.N_ROWS * RECORD_DTYPE.itemsize


def test_csv_export_has_the_documented_columns():
    buf = io.StringIO()
    n = export_csv(read_flight(G.GOLDEN), buf)
    lines = buf.getvalue().splitlines()
    assert n == G.N_ROWS and len(lines) == G.N_ROWS + 1
    assert lines[0].split(",") == CSV_COLUMNS
    first = dict(zip(CSV_COLUMNS, lines[1].split(","), strict=True))
    assert first["battery_v"] == "nan" and first["fresh"] == "1" and first["mode"] == "DISARMED"
    assert [first[f"imu_a{a}_mps2"] for a in "xyz"] == ["0", "-0.25", "-9.75"]
    second = dict(zip(CSV_COLUMNS, lines[2].split(","), strict=True))
    assert all(second[c] == "nan" for c in CSV_COLUMNS[-6:])  # no IMU sample: NaN
    last = dict(zip(CSV_COLUMNS, lines[-1].split(","), strict=True))
    assert float(last["battery_v"]) == 3.5 and last["saturated"] == "1"
    assert [float(last[f"imu_{a}_radps"]) for a in "pqr"] == [0.5, -0.0625, 0.125]


def test_the_format_2_golden_file_is_still_read():
    """Format 2 (196-byte records, no IMU), the file its writer made: every field it has as
    the format-3 golden file has it, the IMU NaN."""
    f, g = read_flight(GOLDEN_V2), read_flight(G.GOLDEN)
    assert f.header["format"] == 2 and f.header["record_size"] == 196 and f.torn_bytes == 0
    assert f.rows.dtype == RECORD_DTYPE and f.rows.size == g.rows.size
    for name in RECORD_DTYPE.names:
        if name in ("imu_acc", "imu_gyro"):
            assert np.all(np.isnan(f.rows[name]))
        else:
            np.testing.assert_array_equal(f.rows[name], g.rows[name])


def test_a_format_1_file_is_still_read(tmp_path):
    """Format 1 (192-byte records, no ``battery_v``, no IMU): read, those NaN."""
    from bridge.flight.recorder import RECORD_DTYPE_V1

    g = read_flight(G.GOLDEN)
    old = np.zeros(g.rows.size, dtype=RECORD_DTYPE_V1)
    for name in RECORD_DTYPE_V1.names:
        old[name] = g.rows[name]
    h = dict(g.header, format=1, record_size=RECORD_DTYPE_V1.itemsize)
    hb = json.dumps(h).encode()
    p = tmp_path / "old.flight"
    p.write_bytes(MAGIC + len(hb).to_bytes(4, "little") + hb + old.tobytes())
    f = read_flight(p)
    assert f.rows.size == g.rows.size and np.all(np.isnan(f.rows["battery_v"]))
    assert np.all(np.isnan(f.rows["imu_acc"])) and np.all(np.isnan(f.rows["imu_gyro"]))
    np.testing.assert_array_equal(f.rows["x_est"], g.rows["x_est"])

"""The golden flight file of docs/flight-files.md: what the recorder writes for a fixed flight.

``python tests/golden_flight.py`` regenerates ``tests/data/golden.flight`` — only in the same
commit as a change of the flight-file format (which bumps ``FORMAT_VERSION``).
``tests/test_flight_file_golden.py`` checks that the reader reads the checked-in file and
that the writer reproduces its records byte for byte.
"""

from __future__ import annotations

import datetime as dt
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bridge.flight.recorder import FlightRecorder  # noqa: E402

GOLDEN = Path(__file__).resolve().parent / "data" / "golden.flight"
START = dt.datetime(2026, 12, 18, 1, 2, 3, tzinfo=dt.UTC)
PID = 4242
META = {"gains": {"id": "golden", "sha256": "0" * 64}, "backend": "sim+udp://golden"}
N_ROWS = 5


def rows() -> list[tuple]:
    """The flight's records: arguments of :meth:`FlightRecorder.record` (exact in float32)."""
    out = []
    for i in range(N_ROWS):
        t = 0.005 * i
        x = [0.25 * k - 0.5 * i for k in range(12)]
        obs = [math.nan] * 12 if i % 2 else x
        ref = [0.125 * k for k in range(11)]
        u = [1000.0 * (i + 1)] * 4
        battery = math.nan if i == 0 else 4.0 - 0.125 * i
        # the raw IMU of a sensor link; None (NaN) on the odd rows, as a truth link's
        acc = None if i % 2 else [0.5 * i, -0.25, -9.75]
        gyro = None if i % 2 else [0.125 * i, -0.0625, 0.03125 * i]
        out.append((t, 100.0 + t, t, i % 2 == 0, obs, x, ref, u, i % 3, 1000 * i,
                    2000 + i, i == 4, battery, acc, gyro))
    return out


def write(directory: Path) -> Path:
    """Record the golden flight into ``directory``; the file's path."""
    rec = FlightRecorder(directory, "golden", meta=META, utc_now=lambda: START, pid=PID)
    path = rec.begin()
    for r in rows():
        rec.record(*r)
    rec.end("golden")
    rec.close()  # joins the writer thread: the file is complete
    return path


if __name__ == "__main__":
    import shutil
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        p = write(Path(d))
        GOLDEN.parent.mkdir(exist_ok=True)
        shutil.copyfile(p, GOLDEN)
    print(f"wrote {GOLDEN} ({GOLDEN.stat().st_size} bytes)")

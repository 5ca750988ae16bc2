"""The flight recorder: every tick of every flight, in a file that survives SIGKILL.

File format (``*.flight``, little-endian)::

    b"SPHILFLT"                magic (8 bytes)
    uint32 header_len          length of the JSON header that follows (bytes)
    header (UTF-8 JSON)        {"format": 3, "dtype": [...], "record_size": N, "vehicle", ...}
    record × n                 fixed-size binary rows (numpy structured dtype RECORD_DTYPE)

The loop fills a preallocated in-memory block (no allocation per tick); the process's
writer thread (one for every recorder of the process, :class:`_Writer`) appends full or
ageing blocks to the file with ``os.write`` (the data is in the kernel once written, so a
SIGKILL of the service loses only what was still in memory: at most ``flush_interval_s``
+ :data:`WRITER_PERIOD_S`, ≤ 1 s) and ``fsync``\\ s each file about once a second.
:func:`read_flight` ignores a torn last record.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import queue
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bridge.flight.supervisor import Mode
from bridge.flight.turns import side_turn

__all__ = ["RECORD_DTYPE", "FlightRecorder", "Flight", "read_flight", "read_events", "MAGIC",
           "MODE_NAMES", "write_problem", "WRITER_PERIOD_S"]

#: The writer thread wakes this often to write what the recorders handed over (s). A
#: hand-over does not wake it (a fleet's fifty vehicles hand over 200 blocks a second);
#: a flight's opening, ``drain`` and ``close`` do.
WRITER_PERIOD_S = 0.1

MAGIC = b"SPHILFLT"
#: 3 (2026-12-20): the newest raw IMU sample, ``imu_acc`` and ``imu_gyro`` (220-byte
#: records); 2 (2026-12-18): ``battery_v`` (196-byte records, still read: IMU NaN); 1:
#: 192-byte records, still read (``battery_v`` and IMU NaN).
FORMAT_VERSION = 3
MODE_NAMES = [m.value for m in Mode]

#: One row per tick. Flags: bit 0 fresh observation this tick, bit 1 controller saturated.
RECORD_DTYPE = np.dtype([
    ("t_s", "<f8"),            # loop time (plant time in lockstep) (s)
    ("wall_s", "<f8"),         # monotonic wall time (s)
    ("obs_t_s", "<f8"),        # vehicle time of the newest observation (s)
    ("x_obs", "<f4", (12,)),   # observation's state (truth links; NaN otherwise)
    ("x_est", "<f4", (12,)),   # state estimate
    ("ref", "<f4", (11,)),     # reference (Ref order)
    ("u", "<f4", (4,)),        # command ω² (rad²/s²)
    ("period_err_us", "<f4"),  # deadline error (µs; 0 in lockstep)
    ("compute_us", "<f4"),     # tick compute time (µs)
    ("mode", "u1"),            # index into MODE_NAMES
    ("flags", "u1"),
    ("_pad", "u1", (2,)),
    ("battery_v", "<f4"),      # battery voltage the vehicle reported last (V; NaN unknown)
    ("imu_acc", "<f4", (3,)),  # newest IMU specific force, body FRD (m/s²; NaN: no IMU)
    ("imu_gyro", "<f4", (3,)),  # newest IMU body rates p, q, r, FRD (rad/s; NaN: no IMU)
])
#: The fields each older format lacks (read only: NaN in what :func:`read_flight` returns).
_ADDED = {1: ("battery_v", "imu_acc", "imu_gyro"), 2: ("imu_acc", "imu_gyro")}
#: Format 2's rows (read only): format 3's without the IMU.
RECORD_DTYPE_V2 = np.dtype([(n, RECORD_DTYPE.fields[n][0]) for n in RECORD_DTYPE.names
                            if n not in _ADDED[2]])
#: Format 1's rows (read only): the same without ``battery_v``.
RECORD_DTYPE_V1 = np.dtype([(n, RECORD_DTYPE.fields[n][0]) for n in RECORD_DTYPE.names
                            if n not in _ADDED[1]])

_COLS = ("t_s", "wall_s", "obs_t_s", "x_obs", "x_est", "ref", "u", "period_err_us",
         "compute_us", "mode", "flags", "battery_v", "imu_acc", "imu_gyro")


class FlightRecorder:
    """Writes one ``.flight`` file per flight (``begin`` … ``end``).

    Parameters
    ----------
    directory : Path
        Created if missing.
    vehicle : str
    meta : dict
        Extra header fields (gain table id/sha, config summary).
    flush_interval_s : float
        Blocks are handed to the writer at least this often (s, wall time).
    block_rows : int
        Rows per in-memory block.
    utc_now : callable or None
        Returns the UTC start time of a flight (``datetime``; default the clock): the file
        name and ``started_utc`` (a test injects a fixed one).
    pid : int or None
        The process id in file names (default ``os.getpid()``).
    """

    def __init__(self, directory: Path, vehicle: str, meta: dict | None = None,
                 flush_interval_s: float = 0.25, block_rows: int = 256,
                 utc_now: Callable[[], _dt.datetime] | None = None, pid: int | None = None):
        self._utc_now = utc_now or (lambda: _dt.datetime.now(_dt.UTC))
        self._pid = os.getpid() if pid is None else int(pid)
        self.directory = Path(directory)
        self.vehicle = vehicle
        self.meta = dict(meta or {})
        self.flush_interval_ns = int(flush_interval_s * 1e9)
        self.block_rows = int(block_rows)
        self._blocks: queue.SimpleQueue = queue.SimpleQueue()  # free blocks
        for _ in range(8):
            self._blocks.put(np.zeros(self.block_rows, dtype=RECORD_DTYPE))
        self._allocated = 8
        #: Most blocks ever held in memory (beyond that, rows are dropped and counted).
        self.max_blocks = 256
        #: to the writer: ("open", flight, path, stamp), (flight, block, n), (flight, None,
        #: 0) = end, ("event", flight, path, text), ("mark", Event)
        self._todo: queue.SimpleQueue = queue.SimpleQueue()
        self._block = None
        self._n = 0
        self._block_ns = 0
        #: the flight being recorded (its number; 0: none), and its events' sidecar
        self._flight = 0
        self._sidecar: tuple[int, Path] | None = None
        self._lock = threading.Lock()
        #: writer thread: the open files by flight number
        self._fds: dict[int, int] = {}
        self.active = False
        self.path: Path | None = None
        self.flights: list[Path] = []
        self.rows = 0
        self.dropped_rows = 0
        self.write_errors = 0
        #: the first failure of the current flight (None: recording fine)
        self.error: str | None = None
        #: failures charged to the flight being recorded (monotonic: the loop acts on each
        #: new one); a previous flight's late write errors only count in write_errors
        self.flight_failures = 0
        self._seq = 0
        # the writer's side (touched by the writer thread only, but _fds: tests look in)
        self._dirty: set[int] = set()  # flights written since their last fsync
        self._failed: set[int] = set()  # flights whose writes failed: no more rows go in
        self._unopened: set[int] = set()  # flights whose file could not be created
        self._last_sync = time.monotonic()
        self._done = threading.Event()  # the writer has taken the close (None)
        self._closed = False
        self._writer = _Writer.join(self)

    # -- loop-thread API -------------------------------------------------------------------
    def check(self, min_free_bytes: int = 0) -> str | None:
        """Why a flight could not be recorded now (folder, permissions, free space), or None.

        Called before ``arm`` (the flight must not start unrecorded by surprise).
        """
        if self._closed:
            return "recorder closed"
        return write_problem(self.directory, min_free_bytes)

    def begin(self) -> Path:
        """Begin a new flight: its rows are recorded from now; the writer thread creates its
        file (header first). Returns the file's path. No file-system call is made here —
        the loop thread calls this (a slow or failing disk must not stretch a tick, nor
        another vehicle's of a shared loop): when the file cannot be created, the writer
        charges that to this flight (:attr:`error`, :attr:`flight_failures`), writes
        nothing of it and leaves no file."""
        if self.active:
            self.end("new flight")
        stamp = self._utc_now().strftime("%Y%m%dT%H%M%SZ")
        self._seq += 1
        path = self.directory / f"{self.vehicle}-{stamp}-{self._pid}-{self._seq}.flight"
        with self._lock:  # the writer charges failures against it (_fail): set first
            self.error = None
            self._flight = self._seq
        self._todo.put(("open", self._seq, path, stamp))
        self._writer.wake()  # the file at once (its creation's failure is the flight's)
        # the sidecar after "open": an event another thread notes from here on comes after it
        self._sidecar = (self._seq, path.with_suffix(".events.jsonl"))
        self.path = path
        self._new_block()
        self.active = True
        return path

    def _fail(self, reason: str, flight: int | None = None) -> None:
        """Count a failure; it is the current flight's (``error``, ``flight_failures``)
        unless it belongs to another flight (``flight``: a previous one still being
        written)."""
        with self._lock:  # the loop thread may be beginning the next flight meanwhile
            self.write_errors += 1
            if flight is None or flight == self._flight:
                if self.error is None:
                    self.error = reason
                self.flight_failures += 1

    def _create(self, path: Path, stamp: str) -> int:
        """The flight's file, with its header (writer thread); OSError leaves no file."""
        self.directory.mkdir(parents=True, exist_ok=True)
        header = {"format": FORMAT_VERSION, "vehicle": self.vehicle,
                  "started_utc": stamp, "record_size": RECORD_DTYPE.itemsize,
                  "dtype": [list(d) if len(d) == 2 else [d[0], d[1], list(d[2])]
                            for d in RECORD_DTYPE.descr],
                  "modes": MODE_NAMES, **self.meta}
        hb = json.dumps(header, default=str).encode()
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_TRUNC, 0o644)
        try:
            _write_all(fd, MAGIC + len(hb).to_bytes(4, "little") + hb)
        except OSError:
            os.close(fd)
            try:
                path.unlink()  # no flight file without its header
            except OSError:
                pass
            raise
        return fd

    def drain(self, timeout_s: float = 5.0) -> bool:
        """Wait until the writer has done everything handed to it so far (any thread but
        the writer); False on timeout."""
        done = threading.Event()
        self._todo.put(("mark", done))
        self._writer.wake()
        return done.wait(timeout_s)

    def _new_block(self) -> None:
        try:
            self._block = self._blocks.get_nowait()
        except queue.Empty:
            if self._allocated < self.max_blocks:
                # the writer is behind: grow the pool (rare) rather than lose rows
                self._block = np.zeros(self.block_rows, dtype=RECORD_DTYPE)
                self._allocated += 1
            else:
                self._block = None  # far behind: rows are dropped (counted)
        self._n = 0
        self._block_ns = time.monotonic_ns()
        b = self._block
        # column views of the block: one indexed store per field, no row object per tick
        self._cols = None if b is None else tuple(b[n] for n in _COLS)
        if b is not None:
            # a row without an IMU sample stores none: NaN from here (a truth link's rows)
            b["imu_acc"] = np.nan
            b["imu_gyro"] = np.nan

    def record(self, t_s, wall_s, obs_t_s, fresh, x_obs, x_est, ref, u, mode_code,
               period_err_ns, compute_ns, saturated, battery_v: float = math.nan,
               imu_acc=None, imu_gyro=None) -> None:
        """Append one row (loop thread).

        ``x_obs``, ``x_est`` (12,), ``ref`` (11,) and ``u`` (4,) as in :data:`RECORD_DTYPE`;
        ``imu_acc`` (3,) the newest IMU sample's specific force (m/s², body FRD) and
        ``imu_gyro`` (3,) its rates (rad/s, body FRD); both None (NaN) when the link has
        given no IMU sample.
        """
        if not self.active:
            return
        b = self._block
        if b is None:
            self.dropped_rows += 1
            self._new_block()
            return
        i = self._n
        c = self._cols
        c[0][i] = t_s
        c[1][i] = wall_s
        c[2][i] = obs_t_s
        c[3][i] = x_obs
        c[4][i] = x_est
        c[5][i] = ref
        c[6][i] = u
        c[7][i] = period_err_ns * 1e-3
        c[8][i] = compute_ns * 1e-3
        c[9][i] = mode_code
        c[10][i] = (1 if fresh else 0) | (2 if saturated else 0)
        c[11][i] = battery_v
        if imu_acc is not None:
            c[12][i] = imu_acc
            c[13][i] = imu_gyro
        self._n = i + 1
        self.rows += 1
        if self._n >= self.block_rows:
            self._hand_over()

    def service(self) -> None:
        """Hand an ageing partial block to the writer (called every tick; cheap)."""
        if self.active and self._n and \
                time.monotonic_ns() - self._block_ns >= self.flush_interval_ns:
            self._hand_over()

    def _hand_over(self) -> None:
        if self._block is not None and self._n:
            self._todo.put((self._flight, self._block, self._n))
        elif self._block is not None:
            self._blocks.put(self._block)
        self._new_block()

    def note_event(self, ev: dict) -> None:
        """Append a supervisor event to the flight's ``.events.jsonl`` sidecar (any thread;
        ``ev`` is not changed afterwards). The writer encodes it, in its side turn
        (bridge/flight/turns.py): the loop thread only hands the dict over."""
        sidecar = self._sidecar  # one read: its flight and its path together
        if self.active and sidecar is not None:
            self._todo.put(("event", *sidecar, ev))

    def end(self, reason: str = "") -> None:
        """Close the current flight (its rows are written by the writer thread)."""
        if not self.active:
            return
        self._hand_over()
        if self._block is not None:
            self._blocks.put(self._block)
            self._block = None
        self._todo.put((self._flight, None, 0))
        with self._lock:
            self._flight = 0
            self._sidecar = None
        self.active = False

    # -- writer thread ---------------------------------------------------------------------
    def _write_pending(self, now: float) -> bool:
        """Do what was handed over before this call (not what comes meanwhile: a recorder
        fed without pause must not keep the writer from the others), and the fsyncs that
        are due (writer thread). True once the recorder's close has been taken: its files
        are closed, and the writer is done with it."""
        todo = self._todo
        closed = False
        dirty, fds = self._dirty, self._fds
        try:
            for _ in range(todo.qsize()):
                try:
                    item = todo.get_nowait()
                except queue.Empty:
                    break
                if item is None:
                    closed = True
                    break
                self._write_item(item)
            if dirty and now - self._last_sync >= 1.0:
                for flight in list(dirty):
                    try:
                        os.fsync(fds[flight])
                    except (OSError, KeyError):
                        dirty.discard(flight)
                self._last_sync = now
        finally:
            if closed:
                for fd in list(fds.values()):  # flights never ended (end() ends each one)
                    try:
                        os.close(fd)
                    except OSError:
                        pass
                fds.clear()
                self._done.set()
        return closed

    def _write_item(self, item: tuple) -> None:
        fds, dirty, failed, unopened = self._fds, self._dirty, self._failed, self._unopened
        kind = item[0]
        if kind == "mark":
            item[1].set()
        elif kind == "open":
            _k, flight, path, stamp = item
            try:
                fds[flight] = self._create(path, stamp)
                self.flights.append(path)
            except OSError as exc:
                failed.add(flight)
                unopened.add(flight)
                self._fail(f"cannot open a flight file in {self.directory}: "
                           f"{exc.strerror or exc}", flight)
        elif kind == "event":
            _k, flight, path, ev = item
            if flight in unopened:  # no flight file: no sidecar beside it either
                return
            with side_turn():  # Python work, in the real-time loop's slack; the file below
                text = json.dumps(ev, default=str)
            try:
                with open(path, "a", encoding="utf-8") as fh:
                    fh.write(text + "\n")
            except OSError as exc:
                self._fail(f"event sidecar: {exc.strerror or exc}", flight)
        else:
            flight, block, n = item
            fd = fds.get(flight)
            if block is None:
                failed.discard(flight)
                unopened.discard(flight)
                dirty.discard(flight)
                if fd is not None:
                    del fds[flight]
                    try:
                        os.fsync(fd)
                    except OSError:
                        pass
                    os.close(fd)
                return
            if fd is not None and flight not in failed:
                try:
                    end = os.lseek(fd, 0, os.SEEK_END)
                    _write_all(fd, block[:n].tobytes())
                    dirty.add(flight)
                except OSError as exc:
                    # the file stops at the last whole row: cut what a short write left of
                    # this block, and write nothing more into it
                    try:
                        os.ftruncate(fd, end)
                    except OSError:
                        pass
                    failed.add(flight)
                    self.dropped_rows += n
                    self._fail(f"write failed: {exc.strerror or exc}", flight)
            else:
                self.dropped_rows += n
            self._blocks.put(block)

    def close(self, timeout_s: float = 5.0) -> None:
        """End the flight, write everything, stop the writer (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.end("recorder closed")
        self._todo.put(None)
        self._writer.wake()
        # the writer lets go of this recorder once it has done its work, however late: a
        # timeout here (a stalled disk) loses nothing handed over
        self._done.wait(timeout_s)


class _Writer:
    """The writer thread of every recorder of the process (``flight-recorder``).

    It wakes every :data:`WRITER_PERIOD_S`, or when a recorder asks (:meth:`wake`), and
    does each recorder's pending work in turn. It starts with the first recorder and ends
    with the last one's close. One thread, not one per recorder: a fleet's hand-overs
    wake nothing, and its writes share one wake-up. A disk that stalls a write delays the
    other recorders' writing (never a tick: the loop only queues): their blocks wait in
    memory, and rows are dropped (counted) only beyond ``max_blocks`` per recorder.
    """

    _lock = threading.Lock()
    _current: _Writer | None = None

    def __init__(self) -> None:
        self.recorders: list[FlightRecorder] = []
        self._wake = threading.Event()
        self.thread = threading.Thread(target=self._run, name="flight-recorder",
                                       daemon=True)

    @classmethod
    def join(cls, rec: FlightRecorder) -> _Writer:
        """The process's writer, started if none runs, with ``rec`` among its recorders."""
        with cls._lock:
            w = cls._current
            if w is None:
                w = cls._current = cls()
                w.recorders = [rec]
                w.thread.start()
            else:
                w.recorders = [*w.recorders, rec]  # copy on write: the thread iterates it
            return w

    def leave(self, rec: FlightRecorder) -> None:
        """``rec``'s close is done (writer thread): the thread ends with the last one."""
        with _Writer._lock:
            self.recorders = [r for r in self.recorders if r is not rec]
            if not self.recorders and _Writer._current is self:
                _Writer._current = None
                self._wake.set()

    def wake(self) -> None:
        """Do the pending work now, not at the next period."""
        self._wake.set()

    def _run(self) -> None:
        while True:
            self._wake.wait(WRITER_PERIOD_S)
            self._wake.clear()
            with _Writer._lock:
                recorders = self.recorders
                if not recorders and _Writer._current is not self:
                    return
            now = time.monotonic()
            for rec in recorders:
                try:
                    done = rec._write_pending(now)
                except Exception:  # noqa: BLE001 - one recorder's bug is not the others'
                    rec._fail("writer: internal error")
                    done = rec._done.is_set()
                if done:
                    self.leave(rec)


def write_problem(directory: Path, min_free_bytes: int = 0) -> str | None:
    """Why flight files cannot be written to ``directory`` now, or None.

    Creates the folder if missing, writes and removes a 512-byte probe file, and checks
    that the file system has ``min_free_bytes`` free.
    """
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        # a name of its own (the vehicles of a fleet share a folder, and their arms are
        # checked side by side: one name per process made one probe delete another's)
        fd, probe = tempfile.mkstemp(prefix=".write-check-", dir=directory)
        try:
            if os.write(fd, b"x" * 512) != 512:
                return f"short write to {directory}"
        finally:
            os.close(fd)
            os.unlink(probe)
        st = os.statvfs(directory)
    except OSError as exc:
        return f"cannot write flight files to {directory}: {exc.strerror or exc}"
    free = st.f_bavail * st.f_frsize
    if free < min_free_bytes:
        return (f"only {free / 1e6:.1f} MB free in {directory} (recorder.min_free_mb "
                f"{min_free_bytes / 1e6:g})")
    return None


def _write_all(fd: int, data: bytes) -> None:
    """``os.write`` until everything is written (a short write is not an error: retry the
    rest); raises OSError when the kernel refuses (ENOSPC, EIO, …) or writes nothing."""
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        if n <= 0:
            raise OSError(28, "no progress writing (disk full?)")
        view = view[n:]


@dataclass
class Flight:
    """A flight read back.

    Attributes
    ----------
    path : Path
    header : dict
    rows : ndarray of RECORD_DTYPE
    torn_bytes : int
        Bytes of an incomplete last record that were ignored.
    """

    path: Path
    header: dict
    rows: np.ndarray
    torn_bytes: int

    @property
    def modes(self) -> list[str]:
        """Mode name per row."""
        names = self.header.get("modes", MODE_NAMES)
        return [names[i] for i in self.rows["mode"]]


def read_events(path: str | Path) -> list[dict]:
    """The supervisor events of a flight (its ``.events.jsonl`` sidecar; [] if none).

    A torn last line (the service was killed mid-write) is ignored.
    """
    side = Path(path).with_suffix(".events.jsonl")
    out = []
    if side.exists():
        for line in side.read_text(encoding="utf-8").splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                continue
    return out


def read_flight(path: str | Path) -> Flight:
    """Read a ``.flight`` file, tolerating a torn last record.

    Raises
    ------
    ValueError
        Not a flight file, unknown format version, or a header that does not parse.
    """
    path = Path(path)
    data = path.read_bytes()
    if len(data) < 12 or data[:8] != MAGIC:
        raise ValueError(f"{path}: not a spider-hil flight file (bad magic)")
    hl = int.from_bytes(data[8:12], "little")
    if 12 + hl > len(data):
        raise ValueError(f"{path}: truncated header")
    try:
        header = json.loads(data[12:12 + hl])
    except ValueError as exc:
        raise ValueError(f"{path}: bad header: {exc}") from None
    dtypes = {1: RECORD_DTYPE_V1, 2: RECORD_DTYPE_V2, FORMAT_VERSION: RECORD_DTYPE}
    dt = dtypes.get(header.get("format"))
    if dt is None:
        raise ValueError(f"{path}: flight format {header.get('format')!r}, this reader "
                         f"reads {', '.join(str(k) for k in sorted(dtypes))}")
    if header.get("record_size") != dt.itemsize:
        raise ValueError(f"{path}: record size {header.get('record_size')} != "
                         f"{dt.itemsize}")
    body = memoryview(data)[12 + hl:]
    n = len(body) // dt.itemsize
    raw = np.frombuffer(body[:n * dt.itemsize], dtype=dt)
    if dt is RECORD_DTYPE:
        rows = raw.copy()
    else:  # an older format: the fields it has, the rest NaN
        rows = np.zeros(n, dtype=RECORD_DTYPE)
        for name in dt.names:
            rows[name] = raw[name]
        for name in _ADDED[header["format"]]:
            rows[name] = np.nan
    return Flight(path, header, rows, len(body) - n * dt.itemsize)

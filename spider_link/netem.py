"""A seeded, reusable UDP impairment layer: drop, delay + jitter, duplication, reordering
and byte corruption, per direction.

Two ways to use it:

- in-process: give a :class:`LinkImpairment` to :class:`spider_link.udp.UdpLink`
  (``UdpLink(..., impairment=LinkImpairment(tx=NetemParams(drop_pct=5), seed=1))``); the
  link then impairs what it sends (``tx``) and what it receives (``rx``);
- as a proxy between two peers: :func:`spider_link.proxy.run_proxy` (the ``spider-hil
  netem`` verb).

Everything random comes from per-direction :class:`random.Random` generators seeded from
``(seed, direction)``, so a run with the same seed and the same packet sequence is impaired
the same way. Delayed packets are released by the link's own calls (``send``/``recv``/
``recv_all``), whose waits are shortened to the next release time.
"""

from __future__ import annotations

import dataclasses
import heapq
import random
import threading
import time

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "NetemParams",
    "Impairer",
    "ImpairerStats",
    "LinkImpairment",
    "parse_fault_spec",
    "FAULT_KEYS",
]


class NetemParams(BaseModel):
    """Impairment of one direction of a UDP link (SI units, percentages 0…100).

    Applied to each datagram in this order: drop; corrupt (flip one bit in each of
    ``corrupt_bytes`` random bytes); delay ``delay_s`` ± uniform ``jitter_s`` (never
    negative; jitter alone can reorder); with ``reorder_pct`` an extra ``reorder_delay_s``
    (so later datagrams overtake it); with ``dup_pct`` a second copy, released with its own
    delay draw.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    drop_pct: float = Field(0.0, ge=0.0, le=100.0)
    delay_s: float = Field(0.0, ge=0.0, le=10.0)
    jitter_s: float = Field(0.0, ge=0.0, le=10.0)
    dup_pct: float = Field(0.0, ge=0.0, le=100.0)
    reorder_pct: float = Field(0.0, ge=0.0, le=100.0)
    reorder_delay_s: float = Field(0.010, ge=0.0, le=10.0)
    corrupt_pct: float = Field(0.0, ge=0.0, le=100.0)
    corrupt_bytes: int = Field(1, ge=1, le=64)

    @property
    def active(self) -> bool:
        """False when this does nothing (datagrams pass straight through)."""
        return bool(self.drop_pct or self.delay_s or self.jitter_s or self.dup_pct
                    or self.reorder_pct or self.corrupt_pct)


@dataclasses.dataclass
class ImpairerStats:
    """Per-direction counts."""

    submitted: int = 0
    dropped: int = 0
    corrupted: int = 0
    delayed: int = 0
    reordered: int = 0
    duplicated: int = 0
    released: int = 0

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


class Impairer:
    """Impair one direction of datagrams.

    Parameters
    ----------
    params : NetemParams
    seed : int
        Seed of this direction (combined with ``name``).
    name : str
        Direction name, part of the seed (``"tx"``, ``"rx"``, ``"up"``, ``"down"``).
    """

    def __init__(self, params: NetemParams, seed: int = 0, name: str = "tx"):
        self.params = params
        self.name = name
        self._rng = random.Random(f"spider-netem:{int(seed)}:{name}")
        self._heap: list[tuple[int, int, bytes, object]] = []
        self._seq = 0
        self._lock = threading.Lock()
        self.stats = ImpairerStats()

    def _delay_ns(self) -> int:
        p, rng = self.params, self._rng
        d = p.delay_s
        if p.jitter_s:
            d += rng.uniform(-p.jitter_s, p.jitter_s)
        if p.reorder_pct and rng.random() * 100.0 < p.reorder_pct:
            d += p.reorder_delay_s
            self.stats.reordered += 1
        return max(0, int(d * 1e9))

    def _corrupt(self, data: bytes) -> bytes:
        if not data:
            return data
        b = bytearray(data)
        for _ in range(self.params.corrupt_bytes):
            i = self._rng.randrange(len(b))
            b[i] ^= 1 << self._rng.randrange(8)
        return bytes(b)

    def submit(self, data: bytes, addr, now_ns: int | None = None) -> list[tuple[bytes, object]]:
        """Take one datagram; return what is to go out *now* (possibly nothing).

        Parameters
        ----------
        data : bytes
        addr : object
            Carried along with the datagram (destination or source address).
        now_ns : int, optional
            ``time.monotonic_ns()`` by default.

        Returns
        -------
        list of (bytes, addr)
            Datagrams due now, in order (delayed ones come out of :meth:`pop_due` later).
        """
        p, rng, st = self.params, self._rng, self.stats
        st.submitted += 1
        if not p.active:
            st.released += 1
            return [(data, addr)]
        if now_ns is None:
            now_ns = time.monotonic_ns()
        if p.drop_pct and rng.random() * 100.0 < p.drop_pct:
            st.dropped += 1
            return self.pop_due(now_ns)
        if p.corrupt_pct and rng.random() * 100.0 < p.corrupt_pct:
            data = self._corrupt(data)
            st.corrupted += 1
        copies = 1
        if p.dup_pct and rng.random() * 100.0 < p.dup_pct:
            copies = 2
            st.duplicated += 1
        with self._lock:
            for _ in range(copies):
                d = self._delay_ns()
                if d:
                    st.delayed += 1
                heapq.heappush(self._heap, (now_ns + d, self._seq, data, addr))
                self._seq += 1
        return self.pop_due(now_ns)

    def pop_due(self, now_ns: int | None = None) -> list[tuple[bytes, object]]:
        """Datagrams whose release time has come, in release order."""
        if not self._heap:
            return []
        if now_ns is None:
            now_ns = time.monotonic_ns()
        out = []
        with self._lock:
            h = self._heap
            while h and h[0][0] <= now_ns:
                _, _, data, addr = heapq.heappop(h)
                out.append((data, addr))
        self.stats.released += len(out)
        return out

    def next_due_ns(self) -> int | None:
        """Release time of the next held datagram (monotonic ns), or None."""
        h = self._heap
        return h[0][0] if h else None

    def pending(self) -> int:
        """Datagrams held for later release."""
        return len(self._heap)


class LinkImpairment:
    """The impairment of both directions of one :class:`~spider_link.udp.UdpLink`.

    Parameters
    ----------
    tx : NetemParams, optional
        What the link sends.
    rx : NetemParams, optional
        What the link receives.
    seed : int
        Seed; the two directions get independent streams.
    """

    def __init__(self, tx: NetemParams | None = None, rx: NetemParams | None = None,
                 seed: int = 0):
        self.tx = Impairer(tx or NetemParams(), seed, "tx")
        self.rx = Impairer(rx or NetemParams(), seed, "rx")

    @classmethod
    def from_spec(cls, spec: str, seed: int = 0) -> LinkImpairment:
        """Build from a fault spec with ``rx.``/``tx.`` prefixes (:func:`parse_fault_spec`)."""
        d = parse_fault_spec(spec, ("rx", "tx"))
        return cls(tx=d["tx"], rx=d["rx"], seed=seed)

    def next_due_ns(self) -> int | None:
        a, b = self.tx.next_due_ns(), self.rx.next_due_ns()
        if a is None:
            return b
        if b is None:
            return a
        return min(a, b)

    def stats(self) -> dict:
        return {"tx": self.tx.stats.as_dict(), "rx": self.rx.stats.as_dict()}


#: Keys of a fault spec and the :class:`NetemParams` field (and scale) each sets.
FAULT_KEYS = {
    "drop": ("drop_pct", 1.0),
    "delay_ms": ("delay_s", 1e-3),
    "jitter_ms": ("jitter_s", 1e-3),
    "dup": ("dup_pct", 1.0),
    "reorder": ("reorder_pct", 1.0),
    "reorder_ms": ("reorder_delay_s", 1e-3),
    "corrupt": ("corrupt_pct", 1.0),
    "corrupt_bytes": ("corrupt_bytes", 1),
}


def parse_fault_spec(spec: str | None, directions: tuple[str, str] = ("rx", "tx")
                     ) -> dict[str, NetemParams]:
    """Parse ``"drop=5,delay_ms=10,tx.dup=2,rx.corrupt=1"`` into per-direction params.

    A key without a prefix applies to both directions; ``DIR.key`` to one. Keys: ``drop``,
    ``dup``, ``reorder``, ``corrupt`` (percent), ``delay_ms``, ``jitter_ms``,
    ``reorder_ms`` (milliseconds), ``corrupt_bytes`` (count).

    Parameters
    ----------
    spec : str or None
        The spec; empty or None means no impairment.
    directions : tuple of 2 str
        Allowed direction prefixes.

    Returns
    -------
    dict
        ``{direction: NetemParams}`` for both directions.

    Raises
    ------
    ValueError
        Unknown key or direction, bad number, value out of range (one clear line).
    """
    fields: dict[str, dict] = {d: {} for d in directions}
    for item in (spec or "").replace(";", ",").split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise ValueError(f"fault spec item {item!r} is not KEY=VALUE")
        key, val = (s.strip() for s in item.split("=", 1))
        dirs = directions
        if "." in key:
            d, key = key.split(".", 1)
            if d not in directions:
                raise ValueError(f"fault spec: unknown direction {d!r} in {item!r} "
                                 f"(use {' or '.join(directions)})")
            dirs = (d,)
        if key not in FAULT_KEYS:
            raise ValueError(f"fault spec: unknown key {key!r}; known: "
                             f"{', '.join(FAULT_KEYS)}")
        name, scale = FAULT_KEYS[key]
        try:
            v = int(val) if scale == 1 and name == "corrupt_bytes" else float(val) * scale
        except ValueError:
            raise ValueError(f"fault spec: {item!r} is not a number") from None
        for d in dirs:
            fields[d][name] = v
    out = {}
    for d in directions:
        try:
            out[d] = NetemParams(**fields[d])
        except Exception as exc:  # pydantic ValidationError → one line
            first = exc.errors()[0] if hasattr(exc, "errors") else {"msg": str(exc)}
            loc = ".".join(str(x) for x in first.get("loc", ()))
            raise ValueError(f"fault spec ({d}): {loc} {first['msg']}") from None
    return out

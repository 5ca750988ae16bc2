"""A small UDP datagram link: non-blocking, context-managed, optionally impaired.

The constructor only validates; :meth:`UdpLink.open` binds. Datagrams are returned as
``(bytes, (host, port))`` pairs. With an :class:`~spider_link.netem.LinkImpairment`, what
the link sends goes through its ``tx`` direction and what it receives through ``rx``; held
(delayed) datagrams are released by later calls of :meth:`send`, :meth:`flush`,
:meth:`recv_all` and :meth:`recv`, and :meth:`recv` never waits past the next release.

Hostile input (a link to one vehicle, ``peer_only=True``): the socket is ``connect``-ed to
the remote, so the kernel delivers only datagrams from that exact host and port (anything
else never reaches the socket's queue, costs us nothing, and cannot crowd it); what still
arrives from another source is dropped and counted (``rx_foreign``). A datagram larger than
``max_datagram_bytes`` is read truncated (``MSG_TRUNC`` gives its real length), dropped and
counted (``rx_oversize``) before anyone decodes it; :meth:`recv_all` reads at most
``max_datagrams`` a call, so one call's work is bounded whatever is queued. Send errors of
any kind (``ENETDOWN`` when the Bluetooth interface drops, …) are counted
(``tx_errors``, ``last_tx_error``), never raised: a dead link is a link fault for the
caller's timeouts, not a crash.
"""

from __future__ import annotations

import dataclasses
import errno
import math
import os
import select
import socket
import threading
import time

from .netem import LinkImpairment

__all__ = ["UdpLink", "UdpStats", "free_port", "is_loopback", "parse_hostport"]

Addr = tuple[str, int]


def free_port(kind: str = "udp", host: str = "127.0.0.1") -> int:
    """A port free on ``host`` right now (the OS picks it): for tests and child processes.

    Parameters
    ----------
    kind : {"udp", "tcp"}
    host : str
    """
    if kind not in ("udp", "tcp"):
        raise ValueError(f"kind must be 'udp' or 'tcp', got {kind!r}")
    stype = socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM
    with socket.socket(socket.AF_INET, stype) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def is_loopback(host: str) -> bool:
    """Is ``host`` this machine's loopback (``127.x.x.x`` or ``localhost``)?"""
    return host.startswith("127.") or host == "localhost"


def parse_hostport(text: str, default_host: str = "127.0.0.1") -> Addr:
    """Parse ``HOST:PORT`` (or ``:PORT``/``PORT``) into ``(host, port)``.

    Raises
    ------
    ValueError
        Not a valid ``HOST:PORT`` with port 0…65535.
    """
    s = str(text).strip()
    host, sep, port_s = s.rpartition(":")
    if not sep:
        host, port_s = "", s
    host = host.strip("[]") or default_host
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"{text!r} is not HOST:PORT") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"port {port} out of range 0..65535 in {text!r}")
    return host, port


@dataclasses.dataclass
class UdpStats:
    """Datagram counts of a link (after impairment on tx, before it on rx)."""

    tx_datagrams: int = 0
    tx_bytes: int = 0
    tx_errors: int = 0
    rx_datagrams: int = 0
    rx_bytes: int = 0
    rx_foreign: int = 0
    rx_oversize: int = 0
    last_tx_error: str = ""

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


#: How old the kernel's drop counts may be when a link reports them (s).
KERNEL_DROPS_MAX_AGE_S = 0.5
_drops_lock = threading.Lock()
_drops: tuple[float, dict[int, int]] = (-math.inf, {})


def _kernel_drops_table(inode: int) -> dict[int, int]:
    """Socket inode → datagrams the kernel dropped, for every UDP socket of the host
    (``/proc/net/udp`` and ``udp6``), read again when older than
    :data:`KERNEL_DROPS_MAX_AGE_S` or when it lacks ``inode`` (a socket newer than the
    read); empty where the OS has no such file."""
    global _drops
    with _drops_lock:
        t, table = _drops
        now = time.monotonic()
        if now - t < KERNEL_DROPS_MAX_AGE_S and inode in table:
            return table
        table = {}
        for path in ("/proc/net/udp", "/proc/net/udp6"):
            try:
                with open(path) as fh:
                    next(fh, None)
                    for line in fh:
                        f = line.split()
                        if len(f) >= 13:
                            try:
                                table[int(f[9])] = int(f[-1])
                            except ValueError:
                                continue
            except OSError:
                continue
        _drops = (now, table)
        return table


class UdpLink:
    """One bound UDP socket with a default remote.

    Parameters
    ----------
    bind : (host, port)
        Local address; port 0 picks a free one (see :attr:`local_addr` after :meth:`open`).
    remote : (host, port), optional
        Default destination of :meth:`send`; may be set later (``link.remote = addr``).
    impairment : LinkImpairment, optional
        Seeded network impairment of both directions.
    rcvbuf_bytes : int
        Socket receive buffer size asked for.
    peer_only : bool
        Accept datagrams only from ``remote`` (host and port): the socket is connected to
        it at :meth:`open` (needs ``remote``).
    max_datagram_bytes : int
        Larger datagrams are dropped unread (counted in ``stats.rx_oversize``).
    recv_batch : int
        Most datagrams one :meth:`recv_all` / :meth:`recv` call reads (the rest stay
        queued for the next call).
    """

    def __init__(self, bind: Addr = ("127.0.0.1", 0), remote: Addr | None = None,
                 impairment: LinkImpairment | None = None, rcvbuf_bytes: int = 1 << 20,
                 peer_only: bool = False, max_datagram_bytes: int = 65535,
                 recv_batch: int = 4096):
        self.bind = (str(bind[0]), int(bind[1]))
        if not 0 <= self.bind[1] <= 65535:
            raise ValueError(f"bind port {self.bind[1]} out of range")
        self.remote: Addr | None = None if remote is None else (str(remote[0]), int(remote[1]))
        self.impairment = impairment
        self.rcvbuf_bytes = int(rcvbuf_bytes)
        if peer_only and self.remote is None:
            raise ValueError("peer_only needs a remote address")
        if not 1 <= int(max_datagram_bytes) <= 65535:
            raise ValueError(f"max_datagram_bytes {max_datagram_bytes} out of 1…65535")
        self.peer_only = bool(peer_only)
        self.recv_batch = max(1, int(recv_batch))
        self.max_datagram_bytes = int(max_datagram_bytes)
        self._buf = bytearray(self.max_datagram_bytes + 1)
        self._view = memoryview(self._buf)
        self._peer: Addr | None = None
        self.stats = UdpStats()
        self._sock: socket.socket | None = None

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> UdpLink:
        """Bind the socket (idempotent).

        Raises
        ------
        OSError
            The address cannot be bound (message names it).
        """
        if self._sock is not None:
            return self
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf_bytes)
            s.bind(self.bind)
        except OSError as exc:
            s.close()
            raise OSError(exc.errno, f"cannot bind UDP {self.bind[0]}:{self.bind[1]}: "
                                     f"{exc.strerror}") from None
        if self.peer_only:
            assert self.remote is not None
            try:
                ip = socket.getaddrinfo(self.remote[0], self.remote[1], socket.AF_INET,
                                        socket.SOCK_DGRAM)[0][4][0]
                s.connect((ip, self.remote[1]))
            except OSError as exc:
                s.close()
                raise OSError(exc.errno, f"cannot reach UDP peer {self.remote[0]}:"
                                         f"{self.remote[1]}: {exc.strerror}") from None
            self._peer = (ip, self.remote[1])
        s.setblocking(False)
        self._sock = s
        return self

    def close(self) -> None:
        """Close the socket (idempotent). Held delayed datagrams are discarded."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> UdpLink:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._sock is not None

    def fileno(self) -> int:
        return self._require().fileno()

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped for this socket (receive buffer full), or None where
        the OS does not say (Linux: the ``drops`` column of ``/proc/net/udp``, read at most
        every :data:`KERNEL_DROPS_MAX_AGE_S` for all the sockets of the process: the file
        lists every UDP socket of the host, so a fleet reading it per link and per status
        would parse it N² times). Call at status rate, not per tick."""
        if self._sock is None:
            return None
        try:
            inode = os.fstat(self._sock.fileno()).st_ino
        except OSError:
            return None
        return _kernel_drops_table(inode).get(inode)

    @property
    def local_addr(self) -> Addr:
        """The bound ``(host, port)``."""
        h, p = self._require().getsockname()[:2]
        return h, p

    def _require(self) -> socket.socket:
        if self._sock is None:
            raise RuntimeError("UdpLink is not open (call open() or use it as a context "
                               "manager)")
        return self._sock

    # ------------------------------------------------------------------ send
    def _sendto(self, data: bytes, addr: Addr) -> bool:
        try:
            if self._peer is not None and (addr == self.remote or addr == self._peer):
                self._sock.send(data)  # type: ignore[union-attr]
            else:
                self._sock.sendto(data, addr)  # type: ignore[union-attr]
        except OSError as exc:
            # EAGAIN, ECONNREFUSED, ENOBUFS, EHOSTUNREACH, ENETUNREACH, EPERM, ENETDOWN,
            # EMSGSIZE, …: the datagram is lost, as on the wire; the link's timeouts decide
            st = self.stats
            st.tx_errors += 1
            st.last_tx_error = errno.errorcode.get(exc.errno or 0, str(exc))
            return False
        self.stats.tx_datagrams += 1
        self.stats.tx_bytes += len(data)
        return True

    def send(self, data: bytes, addr: Addr | None = None) -> bool:
        """Send one datagram to ``addr`` (default :attr:`remote`).

        Returns
        -------
        bool
            False if the kernel refused it right now (counted in ``stats.tx_errors``);
            True if sent or handed to the impairment layer.

        Raises
        ------
        RuntimeError
            Not open, or no address and no remote.
        """
        self._require()
        dest = addr if addr is not None else self.remote
        if dest is None:
            raise RuntimeError("UdpLink.send: no address given and no remote set")
        imp = self.impairment
        if imp is None:
            return self._sendto(data, dest)
        ok = True
        for d, a in imp.tx.submit(data, dest):
            ok = self._sendto(d, a) and ok
        return ok

    def flush(self) -> None:
        """Send held (delayed) datagrams whose time has come."""
        imp = self.impairment
        if imp is not None and imp.tx.pending():
            for d, a in imp.tx.pop_due():
                self._sendto(d, a)

    # ------------------------------------------------------------------ receive
    def recv_all(self, max_datagrams: int | None = None) -> list[tuple[bytes, Addr]]:
        """Every datagram waiting now, up to ``max_datagrams`` (default ``recv_batch``;
        never blocks).

        Returns
        -------
        list of (bytes, (host, port))
            In arrival order (after rx impairment, if any).
        """
        s = self._require()
        self.flush()
        out: list[tuple[bytes, Addr]] = []
        st = self.stats
        buf, view, cap, peer = self._buf, self._view, self.max_datagram_bytes, self._peer
        for _ in range(self.recv_batch if max_datagrams is None else max_datagrams):
            try:
                # MSG_TRUNC: n is the datagram's real length, whatever fits in buf
                n, addr = s.recvfrom_into(buf, cap + 1, socket.MSG_TRUNC)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue  # an ICMP error for an earlier send (ECONNREFUSED…): no datagram
            st.rx_datagrams += 1
            st.rx_bytes += n
            if n > cap:
                st.rx_oversize += 1
                continue
            if peer is not None and (addr[0] != peer[0] or addr[1] != peer[1]):
                st.rx_foreign += 1
                continue
            out.append((bytes(view[:n]), addr))
        imp = self.impairment
        if imp is None:
            return out
        res: list[tuple[bytes, Addr]] = []
        now = time.monotonic_ns()
        for data, addr in out:
            res.extend(imp.rx.submit(data, addr, now))
        res.extend(imp.rx.pop_due(now))
        return res

    def recv(self, timeout_s: float) -> list[tuple[bytes, Addr]]:
        """Wait up to ``timeout_s`` for at least one datagram; return all waiting.

        Returns
        -------
        list of (bytes, (host, port))
            Possibly empty (timeout).
        """
        s = self._require()
        if self.impairment is None:
            r, _, _ = select.select([s], [], [], max(0.0, timeout_s))
            return self.recv_all() if r else []
        deadline = time.monotonic_ns() + int(max(0.0, timeout_s) * 1e9)
        while True:
            got = self.recv_all()
            if got:
                return got
            now = time.monotonic_ns()
            if now >= deadline:
                return []
            wait_ns = deadline - now
            imp = self.impairment
            if imp is not None:
                nd = imp.next_due_ns()
                if nd is not None:
                    wait_ns = max(0, min(wait_ns, nd - now))
            select.select([s], [], [], wait_ns * 1e-9)

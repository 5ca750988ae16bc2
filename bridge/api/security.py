"""Zenoh session configuration, authentication and access control for the flight bridge.

Everything here builds plain JSON-able dicts for ``zenoh.Config.from_json5``; nothing opens
a session. Facts this relies on (docs/platform-notes.md, the Zenoh section; checked on
zenoh-python 1.10.2):

- ``transport.auth.usrpwd``: a listener checks connecting nodes against a dictionary file of
  ``user:password`` lines; the connecting node presents ``user`` and ``password``.
- ``access_control``: rules (message types, flows, key expressions) bound to subjects (here by
  ``usernames``) through policies. A denied put is dropped silently; a denied query gets no
  reply at all. The node that holds the policy enforces it on its *remote* links, so the
  policy lives in the service session (clients connect to it directly) or in the router
  (clients and services connect to the router).
- With a wrong password a client-mode ``open`` fails, and a peer-mode ``open`` succeeds with
  zero peers unless ``connect.exit_on_failure`` is set (with a finite ``timeout_ms``).

Roles
-----
operator
    May query ``cmd/**``, ``status`` and ``schema``, put ``setpoint``, and read all telemetry.
observer
    May read ``telemetry/**``, ``events``, ``status``, ``schema`` and the ``alive`` token; its
    commands and setpoints are dropped by the policy before they reach the service.
service
    A service identity, scoped to its own vehicle's namespace (``[zenoh] users`` entry with
    ``role = "service"`` and ``vehicle``; needed when the policy lives in a router). Only a
    service declares queryables and publishes in a vehicle's namespace: operators query,
    put setpoints and read; observers read.
"""

from __future__ import annotations

import atexit
import dataclasses
import json
import os
import pathlib
import tempfile
import threading
import weakref
from collections.abc import Callable
from typing import Any, Literal

from bridge.wire import CMD, COMMAND_KEYS, READ_KEYS, STREAM_KEYS

__all__ = [
    "ClosedAtExit",
    "register_exit_hook",
    "COMMAND_KEYS",
    "READ_KEYS",
    "Roles",
    "SecurityError",
    "ServerAuth",
    "access_control_policy",
    "read_dictionary",
    "server_auth",
    "session_config",
]



def register_exit_hook(fn: Callable[[], None]) -> None:
    """Run ``fn`` at interpreter exit *before* non-daemon threads are joined.

    zenoh's threads keep a process with an open session (and declared callbacks) alive
    forever; ``atexit`` runs too late (after ``threading._shutdown`` joins those threads), so
    use the hook :mod:`concurrent.futures` uses, falling back to ``atexit``.
    """
    reg = getattr(threading, "_register_atexit", None)
    if reg is not None:
        try:
            reg(fn)
            return
        except RuntimeError:  # already shutting down
            pass
    atexit.register(fn)


class ClosedAtExit:
    """The objects holding an open Zenoh session, each ended at interpreter exit with its
    ``method`` (:func:`register_exit_hook`: before zenoh's threads are joined), so a
    process that exits with a session still open does not hang.

    Parameters
    ----------
    method : str
        The method that ends one (``"close"``, ``"stop"``); what it raises is ignored.
    """

    def __init__(self, method: str) -> None:
        self._method = method
        self._open: weakref.WeakSet = weakref.WeakSet()
        register_exit_hook(self._end_all)

    def add(self, obj: Any) -> None:
        self._open.add(obj)

    def discard(self, obj: Any) -> None:
        self._open.discard(obj)

    def _end_all(self) -> None:
        for obj in list(self._open):
            try:
                getattr(obj, self._method)()
            except Exception:  # noqa: BLE001 - the others are still ended
                pass


class SecurityError(ValueError):
    """A security setting is invalid (missing dictionary file, unknown user, ...)."""


def read_dictionary(path: pathlib.Path | str | None) -> dict[str, str]:
    """Read a usrpwd dictionary file (``user:password`` per line, ``#`` comments).

    Raises
    ------
    SecurityError
        If the file is missing or a line is malformed (the message names the line).
    """
    if path is None:
        raise SecurityError("zenoh.users_file is not set")
    p = pathlib.Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise SecurityError(f"zenoh.users_file: cannot read {p}: {exc.strerror}") from None
    users: dict[str, str] = {}
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        user, sep, pw = line.partition(":")
        if not sep or not user or not pw:
            raise SecurityError(f"{p}:{n}: expected 'user:password'")
        users[user] = pw
    return users




@dataclasses.dataclass(frozen=True)
class Roles:
    """Usernames by role (see the module docstring)."""

    operators: tuple[str, ...] = ()
    observers: tuple[str, ...] = ()
    #: identities that may do everything in the guarded namespace (a service's own
    #: session guards only its vehicle's, ``spider/<vehicle>``)
    services: tuple[str, ...] = ()
    #: ``(user, vehicle)``: a service identity scoped to ``<namespace>/<vehicle>/**`` (in a
    #: router shared by several vehicles, each service may act for its own vehicle only)
    scoped_services: tuple[tuple[str, str], ...] = ()


@dataclasses.dataclass(frozen=True)
class ServerAuth:
    """What a listening node (service or router) needs to authenticate and authorise.

    Attributes
    ----------
    dictionary_file : Path
        The ``user:password`` file zenoh reads: a private (0600) temporary merge of
        ``users_file`` and inline passwords; :meth:`cleanup` removes it.
    roles : Roles
        Who may do what.
    user, password : str or None
        Credentials this node presents when it connects onwards (to a router).
    """

    dictionary_file: pathlib.Path
    roles: Roles
    user: str | None = None
    password: str | None = None
    temporary: bool = False
    memfd: int | None = None
    scopes: tuple[tuple[str, str], ...] = ()

    def cleanup(self) -> None:
        """Close the in-memory dictionary, or remove the temporary file (idempotent)."""
        if self.memfd is not None:
            try:
                os.close(self.memfd)
            except OSError:
                pass
            object.__setattr__(self, "memfd", None)
        elif self.temporary:
            try:
                self.dictionary_file.unlink()
            except OSError:
                pass


def server_auth(zcfg: Any) -> ServerAuth | None:
    """Derive authentication and roles from the ``[zenoh]`` section of the service config.

    Parameters
    ----------
    zcfg : bridge.flight.config.ZenohConfig
        Uses ``users_file`` (``user:password`` lines), ``users`` (name, optional inline
        password, role), ``service_user`` and ``service_password``.

    Returns
    -------
    ServerAuth or None
        None when neither ``users_file`` nor ``users`` is set (no authentication: anyone
        reaching the endpoint is an operator — keep such endpoints on loopback).

    Raises
    ------
    SecurityError
        Unreadable dictionary, or a user listed in ``users`` without a password anywhere.

    Notes
    -----
    A user present in ``users_file`` but not in ``users`` is an observer (least privilege).
    """
    users_file = getattr(zcfg, "users_file", None)
    users = list(getattr(zcfg, "users", ()) or ())
    if users_file is None and not users:
        return None
    passwords = read_dictionary(users_file) if users_file is not None else {}
    role: dict[str, str] = {u: "observer" for u in passwords}
    for u in users:
        if u.password is not None:
            passwords[u.name] = u.password
        elif u.name not in passwords:
            where = f" or in {users_file}" if users_file else ""
            raise SecurityError(
                f"zenoh.users: user {u.name!r} has no password (set password{where})"
            )
        role[u.name] = u.role
    scopes = tuple(sorted((u.name, u.vehicle) for u in users
                          if u.role == "service" and u.vehicle is not None))
    svc_user = getattr(zcfg, "service_user", None)
    svc_pw = getattr(zcfg, "service_password", None)
    if svc_user is not None and svc_pw is None:
        svc_pw = passwords.get(svc_user)
    if svc_user is not None and svc_pw is not None:
        passwords[svc_user] = svc_pw
    roles = Roles(
        operators=tuple(sorted(u for u, r in role.items() if r == "operator")),
        observers=tuple(sorted(u for u, r in role.items() if r == "observer")),
        services=(svc_user,) if svc_user else (),
        scoped_services=scopes,
    )
    # zenoh's own parser accepts neither comments nor blank lines: always hand it a clean,
    # private merge of the file and the inline passwords — in memory where the OS allows
    # (a memfd: never on disk, gone with the process even after a SIGKILL; its
    # /proc/<pid>/fd path is readable by this user only), else a 0600 temporary file.
    text = "".join(f"{u}:{p}\n" for u, p in passwords.items()).encode()
    if hasattr(os, "memfd_create") and os.path.isdir(f"/proc/{os.getpid()}/fd"):
        fd = os.memfd_create("spider-hil-users", os.MFD_CLOEXEC)
        os.fchmod(fd, 0o600)
        os.write(fd, text)
        return ServerAuth(pathlib.Path(f"/proc/{os.getpid()}/fd/{fd}"), roles, svc_user,
                          svc_pw, temporary=True, memfd=fd, scopes=scopes)
    fd, name = tempfile.mkstemp(prefix="spider-hil-users-", suffix=".txt")
    with os.fdopen(fd, "wb") as fh:
        fh.write(text)
    os.chmod(name, 0o600)
    return ServerAuth(pathlib.Path(name), roles, svc_user, svc_pw, temporary=True,
                      scopes=scopes)


_ALL_MESSAGES = [
    "put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
    "liveliness_token", "liveliness_query", "declare_liveliness_subscriber",
]


def access_control_policy(roles: Roles, namespace: str = "spider/*") -> dict[str, Any]:
    """Generate the ``access_control`` section for the service's (or router's) session.

    Parameters
    ----------
    roles : Roles
        Operator, observer and service usernames.
    namespace : str
        Key prefix of the vehicles this node guards: ``spider/<vehicle>`` for a service,
        ``spider/*`` for a router shared by several vehicles.

    Returns
    -------
    dict
        Deny-by-default policy: observers read; operators read and command; service
        identities may do everything under ``namespace`` (needed behind a router).
    """
    ns = namespace.rstrip("/")
    read = [f"{ns}/{k}" for k in READ_KEYS]
    streams = [f"{ns}/{k}" for k in STREAM_KEYS]
    rules = [
        # What flows from the vehicle to a reader: samples, replies, declarations.
        {"id": "read_egress", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete", "reply", "declare_queryable", "liveliness_token"],
         "key_exprs": read},
        # What a reader may ask for.
        {"id": "read_ingress", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "query", "liveliness_query",
                      "declare_liveliness_subscriber"],
         "key_exprs": read},
        # Commands: an operator's queries on cmd/** in, the service's replies and queryable
        # declarations out. Never a queryable *in*: an operator who could declare one on
        # cmd/** could answer — or swallow — another operator's kill.
        {"id": "command", "permission": "allow", "flows": ["ingress"],
         "messages": ["query"], "key_exprs": [f"{ns}/{CMD}/**"]},
        {"id": "command_reply", "permission": "allow", "flows": ["egress"],
         "messages": ["reply", "declare_queryable"], "key_exprs": [f"{ns}/{CMD}/**"]},
        # Streamed setpoints and motion-capture poses: the operator's puts in, the service's
        # subscribers out.
        {"id": "setpoint", "permission": "allow", "flows": ["ingress"],
         "messages": ["put"], "key_exprs": streams},
        {"id": "setpoint_sub", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_subscriber"], "key_exprs": streams},
        {"id": "service_all", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": list(_ALL_MESSAGES), "key_exprs": [f"{ns}/**"]},
    ]
    root = ns[:-2] if ns.endswith("/*") else ns.rsplit("/", 1)[0]
    scoped: dict[str, list[str]] = {}
    for user, vehicle in roles.scoped_services:
        if ns.endswith("/*") or ns == f"{root}/{vehicle}":
            scoped.setdefault(vehicle, []).append(user)
    for vehicle in sorted(scoped):  # one rule per vehicle; ids cannot collide with ours
        rules.append({"id": f"vehicle:{vehicle}", "permission": "allow",
                      "flows": ["ingress", "egress"], "messages": list(_ALL_MESSAGES),
                      "key_exprs": [f"{root}/{vehicle}/**"]})
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    groups = [
        ("services", roles.services, ["service_all"]),
        ("operators", roles.operators, ["read_egress", "read_ingress", "command",
                                        "command_reply", "setpoint", "setpoint_sub"]),
        ("observers", roles.observers, ["read_egress", "read_ingress"]),
    ]
    groups += [(f"vehicle:{v}", tuple(users), [f"vehicle:{v}"])
               for v, users in sorted(scoped.items())]
    for name, members, rule_ids in groups:
        if members:
            subjects.append({"id": name, "usernames": list(members)})
            policies.append({"id": name, "subjects": [name], "rules": rule_ids})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def session_config(
    mode: Literal["peer", "client", "router"],
    *,
    listen: list[str] | tuple[str, ...] = (),
    connect: list[str] | tuple[str, ...] = (),
    multicast_scouting: bool = False,
    gossip_scouting: bool = False,
    connect_timeout_s: float | None = None,
    user: str | None = None,
    password: str | None = None,
    auth: ServerAuth | None = None,
    acl_namespace: str = "spider/*",
    tls: Any = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Build a zenoh session configuration (JSON-able dict for ``Config.from_json5``).

    Parameters
    ----------
    mode : {"peer", "client", "router"}
        Zenoh node mode.
    listen, connect : sequence of str
        Explicit endpoints (``tcp/127.0.0.1:7447``); nothing is listened on implicitly.
    multicast_scouting, gossip_scouting : bool
        Scouting; both off by default (no 224.0.0.224 traffic, no surprise peers).
    connect_timeout_s : float or None
        When set, ``open`` fails after this long if no connect endpoint answers (instead of
        a peer opening silently with zero peers, or blocking forever).
    user, password : str or None
        Credentials this node presents when connecting (overrides ``auth.user``).
    auth : ServerAuth or None
        This node checks incoming links against ``auth.dictionary_file`` and enforces
        :func:`access_control_policy` for ``acl_namespace``.
    acl_namespace : str
        Namespace guarded by the policy (``spider/<vehicle>`` or ``spider/*``).
    tls : bridge.flight.config.TlsConfig, dict or None
        Passed through to ``transport.link.tls`` (fields named as in zenoh:
        ``root_ca_certificate``, ``listen_certificate``, ``listen_private_key``,
        ``connect_certificate``, ``connect_private_key``, ``enable_mtls``).
    extra : dict or None
        Raw zenoh entries merged last (dotted keys allowed: ``{"transport.shared_memory":
        {...}}``).
    """
    cfg: dict[str, Any] = {
        "mode": mode,
        "scouting": {
            "multicast": {"enabled": bool(multicast_scouting)},
            "gossip": {"enabled": bool(gossip_scouting)},
        },
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
    }
    if connect and connect_timeout_s is not None:
        cfg["connect"]["timeout_ms"] = int(max(connect_timeout_s, 0.05) * 1000)
        cfg["connect"]["exit_on_failure"] = True
    usrpwd: dict[str, str] = {}
    if auth is not None:
        usrpwd["dictionary_file"] = str(auth.dictionary_file)
        if auth.user and auth.password:
            usrpwd["user"] = auth.user
            usrpwd["password"] = auth.password
        cfg["access_control"] = access_control_policy(auth.roles, acl_namespace)
    if user is not None:
        usrpwd["user"] = user
        usrpwd["password"] = password or ""
    if usrpwd:
        cfg.setdefault("transport", {})["auth"] = {"usrpwd": usrpwd}
    if tls:
        fields = tls.model_dump() if hasattr(tls, "model_dump") else dict(tls)
        t = {k: (str(v) if isinstance(v, pathlib.Path) else v)
             for k, v in fields.items() if v not in (None, False)}
        if t:
            cfg.setdefault("transport", {}).setdefault("link", {})["tls"] = t
    for key, value in (extra or {}).items():
        d = cfg
        parts = key.split(".")
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        if isinstance(value, dict) and isinstance(d.get(parts[-1]), dict):
            d[parts[-1]] = {**d[parts[-1]], **value}
        else:
            d[parts[-1]] = value
    return cfg


def to_json5(cfg: dict[str, Any]) -> str:
    """Serialise a configuration dict for ``zenoh.Config.from_json5``."""
    return json.dumps(cfg)

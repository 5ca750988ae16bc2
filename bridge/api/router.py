"""``spider-hil router``: a zenoh session in router mode, for several machines/vehicles.

No ``zenohd`` is installable here (docs/platform-notes.md, "Eclipse Zenoh"); a Python session
opened with ``"mode": "router"`` routes between clients and peers (no REST or storage plugins).

Layout (see docs/zenoh-api.md)::

    lab PC:    spider-hil router --listen tcp/0.0.0.0:7447
    vehicle:   spider-hil serve --config spider1.toml   # zenoh.connect = [router]
    operator:  spider-hil cmd --connect tcp/<lab-pc>:7447 --vehicle spider1 status

With ``zenoh.users``/``users_file`` in the router's config, the router authenticates every
link and enforces the role policy for ``spider/*`` (a policy is enforced by the node that
receives the message, so behind a router the policy must live in the router).
"""

from __future__ import annotations

import zenoh

from bridge.api.security import (
    ClosedAtExit,
    ServerAuth,
    server_auth,
    session_config,
    to_json5,
)

__all__ = ["Router", "RouterError"]


_OPEN = ClosedAtExit("stop")


class RouterError(RuntimeError):
    """The router could not start (port in use, bad endpoint, bad users file)."""


class Router:
    """A zenoh router session.

    Parameters
    ----------
    listen : list of str
        Endpoints to listen on (``tcp/0.0.0.0:7447``).
    connect : list of str
        Other routers to connect to (a router mesh), optional.
    zenoh_config : bridge.flight.config.ZenohConfig or None
        Source of users/roles (``users_file``, ``users``) and TLS; None = no authentication.
    namespace : str
        First key chunk the policy guards (``spider``); all vehicles ``spider/*``.
    gossip_scouting : bool
        Let peers behind this router discover each other (off by default).
    """

    def __init__(self, listen: list[str], connect: list[str] | None = None, *,
                 zenoh_config: object | None = None, namespace: str = "spider",
                 gossip_scouting: bool = False) -> None:
        self.listen = list(listen)
        self.connect = list(connect or [])
        self.zenoh_config = zenoh_config
        self.namespace = namespace
        self.gossip_scouting = gossip_scouting
        self._auth: ServerAuth | None = None
        self._session: zenoh.Session | None = None

    def config(self) -> dict:
        """The zenoh configuration the router opens with."""
        if self.zenoh_config is not None and self._auth is None:
            if getattr(self.zenoh_config, "service_user", None):
                raise RouterError(
                    "zenoh.service_user in a router's config would let that identity act "
                    "for every vehicle: list each service in [zenoh] users with role = "
                    "\"service\" and vehicle = \"<its vehicle>\"")
            self._auth = server_auth(self.zenoh_config)
        zc = self.zenoh_config
        return session_config(
            "router", listen=self.listen, connect=self.connect,
            gossip_scouting=self.gossip_scouting,
            connect_timeout_s=5.0 if self.connect else None,
            auth=self._auth, acl_namespace=f"{self.namespace}/*",
            tls=getattr(zc, "tls", None) if zc is not None else None)

    def start(self) -> Router:
        """Open the router session; raise :class:`RouterError` with the endpoint."""
        if self._session is not None:
            return self
        try:
            self._session = zenoh.open(zenoh.Config.from_json5(to_json5(self.config())))
        except Exception as exc:
            if self._auth is not None:
                self._auth.cleanup()
            msg = str(exc).split(" at /", 1)[0]
            if "Address already in use" in msg or "os error 98" in msg:
                msg = "address already in use"
            raise RouterError(f"router on {', '.join(self.listen)}: {msg}") from None
        _OPEN.add(self)
        return self

    def stop(self) -> None:
        """Close the session and remove the temporary users file."""
        _OPEN.discard(self)
        if self._session is not None:
            try:
                self._session.close()
            finally:
                self._session = None
        if self._auth is not None:
            self._auth.cleanup()
            self._auth = None

    @property
    def session(self) -> zenoh.Session | None:
        return self._session

    def __enter__(self) -> Router:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

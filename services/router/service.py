"""The robot's Zenoh router: a router-mode session of the Python binding, configured from a JSON5 file.

No ``zenohd`` binary is in the registries we reach, so the router is this process: it opens a
session in ``mode: "router"`` from the file (listen endpoints, TLS, access control), and runs under
the common service runner like every stage, so it has a liveliness token, a status queryable (the
container healthcheck asks it) and a clean SIGTERM stop. Everything it routes is decided by the
file; this module only checks the file before the session opens, so a broken deployment fails with
the file's name and the reason instead of a Rust panic or, worse, an open robot.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from pydantic import Field

from shared.service import Service
from shared.settings import ServiceSettings

DEFAULT_CONFIG = "deploy/zenoh/router.json5"


class RouterConfigError(ValueError):
    """The router's Zenoh config file cannot be used; names the file and the reason."""

    def __init__(self, path: str | os.PathLike, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path = str(path)
        self.reason = reason


class RouterSettings(ServiceSettings):
    """Settings of the router. ``zenoh_config`` (``--config``) is the Zenoh JSON5 file it runs."""

    instance: str = Field("0", description="instance name (one router per robot: 0)")
    zenoh_config: str | None = Field(DEFAULT_CONFIG, description="the router's Zenoh JSON5 config file")


def _get(conf, key: str) -> Any:
    """A config value as Python data, or None when the key is unset."""
    try:
        return json.loads(conf.get_json(key))
    except Exception:  # zenoh raises its own error type for an unset key
        return None


def check_router_config(path: str | os.PathLike):
    """Load and check a router config; returns the ``zenoh.Config``.

    Checks: the file parses, ``mode`` is ``router``, it listens somewhere, every certificate and key
    it names exists, and where it listens on TLS (the farm's door): mutual authentication is on,
    access control is on and denies by default. Raises :class:`RouterConfigError`.
    """
    import zenoh

    p = Path(path)
    if not p.is_file():
        raise RouterConfigError(p, "no such file")
    try:
        conf = zenoh.Config.from_file(str(p))
    except Exception as exc:  # zenoh reports JSON5 and schema errors as one exception type
        raise RouterConfigError(p, f"not a valid Zenoh config ({exc})") from exc
    mode = _get(conf, "mode")
    if mode != "router":
        raise RouterConfigError(p, f"mode is {mode!r}, a router config needs mode: \"router\"")
    listen = _get(conf, "listen/endpoints") or []
    if isinstance(listen, dict):  # per-mode form {router: [...], peer: [...]}
        listen = listen.get("router") or []
    if not listen:
        raise RouterConfigError(p, "listen/endpoints is empty: nothing could reach the router")
    tls = _get(conf, "transport/link/tls") or {}
    for field in ("root_ca_certificate", "listen_private_key", "listen_certificate",
                  "connect_private_key", "connect_certificate"):
        f = tls.get(field)
        if f and not Path(f).is_file():
            raise RouterConfigError(p, f"transport/link/tls/{field}: {f} does not exist "
                                       "(make the certificates with deploy/make-certs.sh)")
    tls_eps = [e for e in listen if str(e).startswith("tls/")]
    if tls_eps:
        # A TLS endpoint is the door for machines off the robot: it must authenticate them, and
        # access control must decide what an authenticated identity may do.
        if not tls.get("enable_mtls"):
            raise RouterConfigError(p, "listens on TLS without transport/link/tls/enable_mtls: "
                                       "any client could connect")
        missing = [f for f in ("root_ca_certificate", "listen_private_key", "listen_certificate")
                   if not tls.get(f)]
        if missing:
            raise RouterConfigError(p, f"TLS endpoint {tls_eps[0]} without transport/link/tls/{missing[0]}")
        acl = _get(conf, "access_control") or {}
        if not acl.get("enabled"):
            raise RouterConfigError(p, "TLS endpoint for the farm but access_control is not enabled")
        if acl.get("default_permission") != "deny":
            raise RouterConfigError(p, "access_control/default_permission must be \"deny\": "
                                       "rights are granted, never assumed")
    return conf


def main(svc: Service) -> None:
    """Service body: the session is the router; report what it listens on and who is connected."""
    session = svc.bus.session
    conf_path = svc.settings.zenoh_config
    listen: list[str] = []
    if conf_path:
        import zenoh

        listen = _get(zenoh.Config.from_file(conf_path), "listen/endpoints") or []

    def info() -> dict[str, Any]:
        return {"zid": str(session.zid()), "config": conf_path, "listen": listen,
                "routers": [str(z) for z in session.info.routers_zid()],
                "peers": [str(z) for z in session.info.peers_zid()]}

    svc.add_info(info)
    svc.log.info("router %s listening on %s", session.zid(), ", ".join(listen) or "(nothing)")

"""Zenoh endpoints and the session fields the stack sets, with no imports beyond ``re`` and ``json``
(Zenoh itself is imported by the caller): the settings, the bus and the healthcheck share them."""

from __future__ import annotations

import json
import re

_ENDPOINT = re.compile(r"^[A-Za-z][A-Za-z0-9+_-]*/\S+$")  # <protocol>/<address>[?metadata][#config]
_IP_PROTOCOLS = {"tcp", "udp", "tls", "quic", "ws"}  # <protocol>/<host>:<port>
_PORT = re.compile(r":(\d+)(?:[?#].*)?$")  # the port of a tcp/udp/tls/quic address, before metadata or config


# what an endpoint looks like, for the messages that refuse one
ENDPOINT_FORM = "<protocol>/<address>, tcp/udp/tls/quic/ws with host:port, the port up to 65535"


def endpoint_port(text: str) -> int | None:
    """The port at the end of an endpoint's address (tcp/0.0.0.0:7447 -> 7447), before any
    ``?metadata`` or ``#config``; None where it has none."""
    m = _PORT.search(str(text))
    return int(m.group(1)) if m else None


def is_endpoint(text: str) -> bool:
    """Whether ``text`` has a Zenoh endpoint's form, ``<protocol>/<address>`` (tcp/10.0.0.2:7447).
    Checked before Zenoh sees it: Zenoh's own refusal is a Rust error dump that names neither the
    setting nor the fix."""
    text = str(text)
    if not _ENDPOINT.match(text):
        return False
    port = endpoint_port(text)  # tcp/127.0.0.1:99999 or :7447x would only ever link to nothing
    if text.split("/", 1)[0].lower() in _IP_PROTOCOLS:
        return port is not None and port <= 65535
    return True


def split_list(text: str) -> list[str]:
    """A comma-separated setting (``tcp/a:7447, tcp/b:7447``) as its non-empty items."""
    return [s.strip() for s in text.split(",") if s.strip()]


def session_fields(mode: str, connect: list[str], listen: list[str], multicast: bool,
                   shm: bool) -> list[tuple[str, str]]:
    """(path, JSON5 value) pairs of a Zenoh config for ``zenoh.Config.insert_json5``."""
    return [("mode", json.dumps(mode)), ("connect/endpoints", json.dumps(list(connect))),
            ("listen/endpoints", json.dumps(list(listen))), ("scouting/multicast/enabled", json.dumps(multicast)),
            ("scouting/gossip/enabled", json.dumps(multicast)), ("transport/shared_memory/enabled", json.dumps(shm))]


def config_get(conf, key: str, default=None):
    """A value of a ``zenoh.Config`` as Python data; ``default`` where the key is unset or unknown."""
    import zenoh

    try:
        return json.loads(conf.get_json(key))
    except (zenoh.ZError, ValueError):
        return default

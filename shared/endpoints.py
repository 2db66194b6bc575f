"""The form of a Zenoh endpoint, checked before Zenoh sees it (its own refusal is a Rust error dump
that names neither the setting nor the fix). No imports beyond ``re``: the healthcheck uses it."""

from __future__ import annotations

import re

_ENDPOINT = re.compile(r"^[A-Za-z][A-Za-z0-9+_-]*/\S+$")  # <protocol>/<address>[?metadata][#config]


def is_endpoint(text: str) -> bool:
    """Whether ``text`` has a Zenoh endpoint's form, ``<protocol>/<address>`` (tcp/10.0.0.2:7447)."""
    return bool(_ENDPOINT.match(str(text)))

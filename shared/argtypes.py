"""argparse types the ``cabbage`` commands share: a bad value is a one-line usage error naming it.

Each raises ``argparse.ArgumentTypeError``, which argparse prints as ``argument --flag: <reason>``
with exit status 2.
"""

from __future__ import annotations

import argparse
import ipaddress

from shared.keys import is_segment


def seconds(text: str) -> float:
    """A duration above 0 s, finite."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not 0 < value < float("inf"):  # nan fails too
        raise argparse.ArgumentTypeError(f"{text!r}: give seconds above 0")
    return value


def seconds_or_zero(text: str) -> float:
    """A duration of 0 s or more, finite."""
    try:
        if float(text) == 0:
            return 0.0
    except ValueError:
        pass
    return seconds(text)


def ipv4(text: str) -> str:
    """A dotted IPv4 address (the Livox SDK 1 protocol knows no host names or IPv6)."""
    try:
        return str(ipaddress.IPv4Address(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: not an IPv4 address (the Livox SDK 1 protocol knows "
                                         "no host names or IPv6)") from None


def port(text: str) -> int:
    """A UDP or TCP port, 0 (a free one) to 65535."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: a port is 0 (a free one) to 65535")
    return value


def host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT``, the port 1 to 65535."""
    host, sep, p = text.rpartition(":")
    if not sep or not host or not p.isdigit() or not 0 < int(p) <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: expected HOST:PORT, the port 1 to 65535")
    return host, int(p)


def robot_or_all(text: str) -> str:
    """A robot name as in the keys (letters, digits, '_', '-', '.'), or ``*`` for every robot."""
    if text != "*" and not is_segment(text):
        raise argparse.ArgumentTypeError(f"{text!r}: a robot name holds only letters, digits, '_', '-' and '.' "
                                         "(or give * for every robot)")
    return text

"""Feeding a running service bad input over real Zenoh, and reading what its status says about it.

:func:`running` serves a service in this process on its own Zenoh session (peer mode, listening on
``tcp/127.0.0.1:<free port>``, scouting off) and connects a second session to it, the sender. The
sender puts raw bytes with any encoding on a key, as a broken or foreign publisher would, and asks
the service's status queryable what it counted and why. :func:`bad_payloads` makes the usual kinds
of bad message from a good one.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import msgpack
import zenoh

from shared import keys
from shared.bus import ZenohBus
from shared.codec import encode, encoding_of
from shared.schemas import Message, Status
from shared.service import Service, serve, wait_for
from shared.settings import ServiceSettings
from shared.testing import free_port, peer_settings


def bad_payloads(good: Message, other: Message) -> dict[str, tuple[bytes, str, str]]:
    """What can be wrong with a payload of ``good``'s schema: ``{what: (payload, encoding, reason)}``,
    where ``reason`` is a part of the reason the codec gives for refusing it.

    Truncated msgpack; another schema (``other``), under its own encoding and under ``good``'s;
    a stamp of the wrong type, NaN, and past int64; an array whose shape asks for more bytes than
    it carries (the first array of the message, if it has one).
    """
    raw = encode(good)
    enc = encoding_of(good)
    sid = good.schema_id()
    out = {
        "truncated msgpack": (raw[: len(raw) // 2], enc, "not a valid payload"),
        "another schema": (encode(other), encoding_of(other), f"where '{sid}' is expected"),
        "another schema under this encoding": (encode(other), enc, f"where '{sid}' is expected"),
    }
    for what, stamp, reason in (("a string stamp", "soon", "header.stamp_ns"),
                                ("a NaN stamp", math.nan, "header.stamp_ns"),
                                ("a stamp past int64", 2**64 - 1, "header.stamp_ns")):
        doc = msgpack.unpackb(raw, raw=False)
        doc["header"]["stamp_ns"] = stamp
        out[what] = (msgpack.packb(doc, use_bin_type=True), enc, reason)
    doc = msgpack.unpackb(raw, raw=False)
    nd = _first_array(doc)
    if nd is not None:
        nd[1] = [10**9] + nd[1][1:]  # a billion rows, the bytes of a few
        out["an array larger than its bytes"] = (msgpack.packb(doc, use_bin_type=True), enc, "bytes, payload has")
    return out


def _first_array(doc: Any) -> list | None:
    if isinstance(doc, dict):
        if "__nd__" in doc:
            return doc["__nd__"]
        for v in doc.values():
            found = _first_array(v)
            if found is not None:
                return found
    return None


class Harness:
    """A served service and a second session that sends to it and queries its status."""

    def __init__(self, svc: Service, sender: ZenohBus):
        self.svc = svc
        self.sender = sender
        self._pubs: dict[str, Any] = {}

    def send(self, key: str, payload: bytes, encoding: str) -> None:
        """Put raw bytes on ``key`` once the service's subscriber is matched (nothing is sent into
        the void while the two sessions are still exchanging declarations)."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.sender.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK)
            assert wait_for(lambda: pub.matching_status.matching, 5.0), f"nobody subscribes to {key}"
        pub.put(payload, encoding=zenoh.Encoding(encoding))

    def put(self, key: str, msg: Message) -> None:
        """Send a good message."""
        self.send(key, encode(msg), encoding_of(msg))

    def status(self) -> Status:
        """The service's answer to its status query, over Zenoh."""
        st = self.svc.settings
        replies = self.sender.get(keys.status(st.robot, self.svc.name, st.instance), Status, timeout=3.0)
        assert len(replies) == 1, replies
        return replies[0][1]

    def counter(self, name: str) -> int:
        return self.status().counters.get(name, 0)

    def wait_counter(self, name: str, n: int, timeout: float = 5.0) -> Status:
        """Poll the status until counter ``name`` reaches ``n``; returns that status."""
        box: list[Status] = []

        def reached() -> bool:
            box[:] = [self.status()]
            return box[0].counters.get(name, 0) >= n

        assert wait_for(reached, timeout, step=0.05), (name, n, box[0].counters if box else None)
        return box[0]


@contextmanager
def running(name: str, settings: ServiceSettings, main, timeout: float = 30.0) -> Iterator[Harness]:
    """Serve ``main`` as service ``name`` on a real Zenoh session of its own; yield a :class:`Harness`.

    ``settings`` gets the session's endpoints here. At the end the service is stopped and must have
    stopped cleanly (exit code 0: no worker died of the bad input).
    """
    port = free_port()
    bus_kw = peer_settings(listen_port=port).model_dump(include={"zenoh_mode", "zenoh_multicast", "zenoh_listen",
                                                                 "zenoh_connect"})
    settings = settings.model_copy(update=bus_kw)
    stop = threading.Event()
    started = threading.Event()
    got: dict[str, Any] = {}

    def run() -> None:
        try:
            got["rc"] = serve(name, settings, main, stop_event=stop,
                              ready=lambda svc: (got.__setitem__("svc", svc), started.set()))
        finally:
            started.set()

    t = threading.Thread(target=run, name=f"serve-{name}", daemon=True)
    t.start()
    try:
        assert started.wait(timeout) and "svc" in got, f"{name} did not start"
        with ZenohBus.open(peer_settings(connect_ports=(port,))) as sender:
            yield Harness(got["svc"], sender)
            assert not got["svc"].failed_workers, got["svc"].failed_workers
    finally:
        stop.set()
        t.join(5.0)
    assert not t.is_alive(), f"{name} did not stop"
    assert got.get("rc") == 0, f"{name} ended with exit code {got.get('rc')}"

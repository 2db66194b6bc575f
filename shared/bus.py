"""The bus: Zenoh sessions, typed publishers and subscriptions that feed worker threads.

A subscription's Zenoh callback only copies the payload into a bounded queue (latest-only for sensor
streams, a bounded FIFO for results); a worker thread decodes and calls the handler. What a full queue
drops, what fails to decode and what a handler raises are counted, logged with the key, and never stop
the service. :class:`ZenohBus` and :class:`shared.fakebus.FakeBus` have the same interface.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, Literal, Self, TypeVar

from shared.codec import DecodeError, decode, encode, encoding_of
from shared.endpoints import session_fields
from shared.schemas import Message
from shared.settings import BusSettings
from shared.stats import Stats

log = logging.getLogger("cabbage.bus")

M = TypeVar("M", bound=Message)
Qos = Literal["drop", "block"]
Mode = Literal["latest", "fifo"]


class BusError(RuntimeError):
    """The Zenoh session could not be opened or configured."""


# --------------------------------------------------------------------------------------------- queue
@dataclass(slots=True)
class Raw:
    """A received payload before decoding."""

    key: str
    payload: bytes
    encoding: str | None
    recv_ns: int


class BoundedQueue:
    """A bounded queue that drops the oldest item when full and counts what it dropped.

    ``depth=1`` is a latest-only channel: a slow consumer always gets the newest sample.
    """

    def __init__(self, depth: int):
        if depth < 1:
            raise ValueError("queue depth must be >= 1")
        self._q: deque[Any] = deque()
        self._depth = depth
        self._cv = threading.Condition()
        self.dropped = 0
        self.closed = False

    def put(self, item: Any) -> bool:
        """Enqueue; returns False when an older item had to be dropped."""
        with self._cv:
            dropped = len(self._q) >= self._depth
            if dropped:
                self._q.popleft()
                self.dropped += 1
            self._q.append(item)
            self._cv.notify()
            return not dropped

    def get(self, timeout: float | None = None) -> Any | None:
        """The oldest item, or None on timeout or close."""
        with self._cv:
            if not self._q and not self.closed:
                self._cv.wait(timeout)
            return self._q.popleft() if self._q else None

    def close(self) -> None:
        with self._cv:
            self.closed = True
            self._cv.notify_all()

    def __len__(self) -> int:
        return len(self._q)


# ------------------------------------------------------------------------------------- subscription
class Subscription(Generic[M]):
    """Decodes queued payloads on a worker thread and calls ``handler(msg)`` for each.

    Counters (in ``stats``, prefixed with ``name``): ``received``, ``decoded``, ``malformed``,
    ``dropped`` (queue overflow) and ``handler_errors``.
    """

    def __init__(self, key: str, schema: type[M], handler: Callable[[M], Any], *, mode: Mode = "latest",
                 depth: int | None = None, stats: Stats | None = None, name: str | None = None,
                 threaded: bool = True):
        self.key = key
        self.schema = schema
        self.handler = handler
        self.queue = BoundedQueue(depth or (1 if mode == "latest" else 64))
        self.stats = stats or Stats()
        self.name = name or schema.SCHEMA.lower()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name=f"sub-{self.name}", daemon=True)
            self._thread.start()

    # Called from the transport (Zenoh callback thread): no heavy work here.
    def push(self, raw: Raw) -> None:
        self.stats.inc(f"{self.name}.received")
        if not self.queue.put(raw):
            self.stats.inc(f"{self.name}.dropped")

    def process(self, raw: Raw) -> None:
        """Decode one payload and hand it over; never raises."""
        try:
            msg = decode(raw.payload, raw.key, raw.encoding, self.schema)
        except DecodeError as exc:
            self.stats.fault(f"{self.name}.malformed", f"{exc.key}: {exc.reason}")
            log.warning("dropped malformed payload on %s: %s", exc.key, exc.reason)
            return
        self.stats.inc(f"{self.name}.decoded")
        try:
            self.handler(msg)
        except Exception as exc:  # a handler bug must not kill the worker; it is counted and logged
            self.stats.fault(f"{self.name}.handler_errors", f"{raw.key}: {type(exc).__name__}: {exc}")
            log.exception("handler for %s failed", raw.key)

    def _run(self) -> None:
        while not self._stop.is_set():
            raw = self.queue.get(timeout=0.1)
            if raw is not None:
                self.process(raw)

    def drain(self) -> int:
        """Process whatever is queued on the calling thread (for threadless use); returns the count."""
        n = 0
        while len(self.queue):
            raw = self.queue.get(0)
            if raw is None:
                break
            self.process(raw)
            n += 1
        return n

    def close(self) -> None:
        self._stop.set()
        self.queue.close()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)


# -------------------------------------------------------------------------------------------- zenoh
def zenoh_config(settings: BusSettings):
    """Build a ``zenoh.Config`` from settings (a config file, if named, wins)."""
    import zenoh

    if settings.zenoh_config:
        try:
            return zenoh.Config.from_file(settings.zenoh_config)
        except Exception as exc:
            raise BusError(f"{settings.zenoh_config}: not a usable Zenoh config ({exc})") from exc
    conf = zenoh.Config()
    listen = list(settings.zenoh_listen)
    if not listen and settings.zenoh_mode == "peer":
        listen = ["tcp/127.0.0.1:0"]  # never listen on every interface by accident
    try:
        for path, value in session_fields(settings.zenoh_mode, settings.zenoh_connect, listen,
                                          settings.zenoh_multicast, settings.zenoh_shm):
            conf.insert_json5(path, value)
    except Exception as exc:
        raise BusError(f"invalid Zenoh settings: {exc}") from exc
    return conf


def open_session(settings: BusSettings, stop: threading.Event | None = None):
    """Open a Zenoh session from settings. Call it after any fork (use the spawn start method).

    A client cannot open without a router; it retries with back-off for ``zenoh_open_timeout_s``
    (or until ``stop`` is set), so services may start before their router.
    """
    import zenoh

    conf = zenoh_config(settings)
    deadline = time.monotonic() + settings.zenoh_open_timeout_s
    delay = 0.1
    while True:
        try:
            return zenoh.open(conf)
        except Exception as exc:
            retry = (settings.zenoh_mode == "client" and "Unable to connect" in str(exc)
                     and time.monotonic() + delay < deadline and not (stop is not None and stop.is_set()))
            where = (f"config file {settings.zenoh_config}" if settings.zenoh_config else
                     f"mode {settings.zenoh_mode}, connect {settings.zenoh_connect}, listen {settings.zenoh_listen}")
            if not retry:
                raise BusError(f"cannot open Zenoh session ({where}): {exc}") from exc
            log.info("no router at %s yet; retrying in %.1f s",
                     settings.zenoh_config or settings.zenoh_connect, delay)
            if stop is not None:
                stop.wait(delay)
            else:
                time.sleep(delay)
            delay = min(delay * 2, 2.0)
            conf = zenoh_config(settings)  # a Config is consumed by open


def connect_endpoints(settings: BusSettings) -> list[str]:
    """The endpoints a session from ``settings`` is meant to reach: CABBAGE_ZENOH_CONNECT, or the
    ``connect/endpoints`` of the config file that replaces it (empty where it cannot be read)."""
    if not settings.zenoh_config:
        return list(settings.zenoh_connect)
    import zenoh

    try:
        return list(json.loads(zenoh.Config.from_file(settings.zenoh_config).get_json("connect/endpoints")) or [])
    except (zenoh.ZError, ValueError):  # the session opened from this file; a key it lacks means none
        return []


class Publisher(Generic[M]):
    """Encodes messages of one schema and puts them on one key."""

    def __init__(self, put: Callable[[bytes], None], key: str, schema: type[M], stats: Stats, name: str,
                 undeclare: Callable[[], None] = lambda: None):
        self.key = key
        self.schema = schema
        self._put = put
        self._undeclare = undeclare
        self.stats = stats
        self.name = name

    def put(self, msg: M) -> int:
        """Publish; returns the payload size in bytes."""
        if not isinstance(msg, self.schema):
            raise TypeError(f"{self.key} carries {self.schema.SCHEMA}, not {type(msg).__name__}")
        payload = encode(msg)
        self._put(payload)
        self.stats.inc(f"{self.name}.published")
        self.stats.inc(f"{self.name}.bytes", len(payload))
        return len(payload)

    def close(self) -> None:
        self._undeclare()


class ZenohBus:
    """The bus over a real Zenoh session. Use as a context manager; closing undeclares everything."""

    def __init__(self, session, stats: Stats | None = None, owns_session: bool = True):
        self.session = session
        self.stats = stats or Stats()
        self._owns = owns_session
        self._closables: list[Any] = []
        self._lock = threading.Lock()
        self.connect_endpoints: list[str] = []  # what the session was told to reach (see links())
        self.connect_source = ""  # the setting they came from, for messages

    @classmethod
    def open(cls, settings: BusSettings, stats: Stats | None = None, stop: threading.Event | None = None) -> ZenohBus:
        bus = cls(open_session(settings, stop), stats)
        bus.connect_endpoints = connect_endpoints(settings)
        bus.connect_source = (f"CABBAGE_ZENOH_CONFIG {settings.zenoh_config}" if settings.zenoh_config
                              else "CABBAGE_ZENOH_CONNECT")
        return bus

    def links(self) -> int:
        """Routers and peers the session is connected to now. A peer whose connect endpoints answer
        nothing opens all the same and retries in the background: without this it looks idle."""
        info = self.session.info
        return len(list(info.routers_zid())) + len(list(info.peers_zid()))

    def _keep(self, obj: Any) -> Any:
        with self._lock:
            self._closables.append(obj)
        return obj

    def publisher(self, key: str, schema: type[M], *, qos: Qos = "drop", express: bool = False,
                  name: str | None = None) -> Publisher[M]:
        import zenoh

        cc = zenoh.CongestionControl.BLOCK if qos == "block" else zenoh.CongestionControl.DROP
        pub = self.session.declare_publisher(key, encoding=zenoh.Encoding(encoding_of(schema)),
                                             congestion_control=cc, express=express)
        p = Publisher(pub.put, key, schema, self.stats, name or schema.SCHEMA.lower(), pub.undeclare)
        return self._keep(p)

    def subscribe(self, key: str, schema: type[M], handler: Callable[[M], Any], *, mode: Mode = "latest",
                  depth: int | None = None, name: str | None = None) -> Subscription[M]:
        sub = Subscription(key, schema, handler, mode=mode, depth=depth, stats=self.stats, name=name)

        def on_sample(sample) -> None:
            sub.push(Raw(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), time.time_ns()))

        zsub = self.session.declare_subscriber(key, on_sample)
        self._keep(_Closer(lambda: (zsub.undeclare(), sub.close())))
        return sub

    def token(self, key: str):
        tok = self.session.liveliness().declare_token(key)
        self._keep(_Closer(tok.undeclare))
        return tok

    def queryable(self, key: str, answer: Callable[[], Message]):
        """Answer every query on ``key`` with ``answer()`` (kept cheap: it runs on a Zenoh thread)."""

        def on_query(query) -> None:
            try:
                msg = answer()
                query.reply(key, encode(msg), encoding=encoding_of(msg))
            except Exception as exc:
                log.exception("status query on %s failed", key)
                query.reply_err(str(exc).encode())

        q = self.session.declare_queryable(key, on_query)
        self._keep(_Closer(q.undeclare))
        return q

    def get(self, selector: str, schema: type[M], timeout: float = 2.0) -> list[tuple[str, M]]:
        """Query every matching queryable; replies that fail to decode are counted and skipped."""
        import zenoh

        out = []
        for reply in self.session.get(selector, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout):
            if reply.ok is None:
                continue
            key = str(reply.ok.key_expr)
            try:
                out.append((key, decode(reply.ok.payload.to_bytes(), key, str(reply.ok.encoding), schema)))
            except DecodeError as exc:
                self.stats.fault("query.malformed", f"reply from {exc.key}: {exc.reason}")
                log.warning("bad reply from %s: %s", exc.key, exc.reason)
        return out

    def alive(self, selector: str, timeout: float = 2.0) -> list[str]:
        """Keys of the liveliness tokens that match ``selector``."""
        return sorted(str(r.ok.key_expr) for r in self.session.liveliness().get(selector, timeout=timeout)
                      if r.ok is not None)

    def put(self, key: str, msg: Message) -> None:
        """One-off publish without declaring a publisher."""
        self.session.put(key, encode(msg), encoding=encoding_of(msg))

    def close(self) -> None:
        with self._lock:
            items, self._closables = self._closables[::-1], []
        for obj in items:
            try:
                obj.close()
            except Exception:
                log.debug("error while closing %r", obj, exc_info=True)
        if self._owns and not self.session.is_closed():
            self.session.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Closer:
    def __init__(self, fn: Callable[[], Any]):
        self._fn = fn

    def close(self) -> None:
        self._fn()

"""Seeded randomised streams with shuffled arrival across topics.

Deep queues: the emitted sets do not depend on how topics interleave. Shallow queues: they do, and
the messages dropped are those of message_filters' rule, checked against ``ReferenceApproxTime``
below: an independent transcription of approximate_time.hpp that keeps every topic as an
append-only list with two cursors (first held message, first message not moved aside), instead of
the deque + past-vector moves of services/sync/policy.py.
"""

from fractions import Fraction

import numpy as np
import pytest

from services.sync.policy import ApproximateTimeSync

MS = 1_000_000


class ReferenceApproxTime:
    """Straightforward cursor-based model of the C++ policy; stamps are ints, messages are stamps."""

    def __init__(self, n, queue, age_penalty=0.1, max_interval=None, bounds=None):
        self.n, self.queue = n, queue
        self.scale = Fraction(1.0 + age_penalty)  # the double's exact value, like the C++ operand
        self.max_interval = float("inf") if max_interval is None else max_interval
        self.bounds = bounds or [0] * n
        self.msgs = [[] for _ in range(n)]
        self.base = [0] * n  # first message still held (past starts here)
        self.cur = [0] * n  # first message of the deque (past = msgs[base:cur])
        self.dropped = [False] * n
        self.cand = None  # tuple of indices
        self.out = []

    def scaled(self, d):
        return int(d * self.scale)  # int() truncates toward zero, as the C++ cast does

    def full(self):
        return all(self.cur[i] < len(self.msgs[i]) for i in range(self.n))

    def head(self, i):
        return self.msgs[i][self.cur[i]]

    def bounds_of(self, times):
        si = min(range(self.n), key=lambda i: (times[i], i))  # earliest, lowest topic on ties
        ei = max(range(self.n), key=lambda i: (times[i], i))  # latest, highest topic on ties
        return si, times[si], ei, times[ei]

    def add(self, topic, stamp):
        self.out = []
        self.msgs[topic].append(stamp)
        if self.full():
            self.process()
        if len(self.msgs[topic]) - self.base[topic] > self.queue:
            self.cur = list(self.base)  # recover everything moved aside
            self.base[topic] += 1  # drop the oldest held message of this topic
            self.cur[topic] = self.base[topic]
            self.dropped[topic] = True
            if self.cand is not None:
                self.cand = None
                self.process()
        return self.out

    def publish(self):
        self.out.append(tuple(self.msgs[i][k] for i, k in enumerate(self.cand)))
        for i, k in enumerate(self.cand):
            self.base[i] = self.cur[i] = k + 1
        self.cand = None

    def process(self):
        while self.full():
            si, st, ei, et = self.bounds_of([self.head(i) for i in range(self.n)])
            for i in range(self.n):
                if i != ei:
                    self.dropped[i] = False
            if self.cand is None:
                if et - st > self.max_interval or self.dropped[ei]:
                    self.base[si] = self.cur[si] = self.cur[si] + 1
                    continue
                self.base = list(self.cur)
                self.cand, self.cs, self.ce = tuple(self.cur), st, et
                self.pivot, self.pt = ei, et
            elif self.scaled(et - self.ce) < st - self.cs:
                self.base = list(self.cur)
                self.cand, self.cs, self.ce = tuple(self.cur), st, et
            self.cur[si] += 1
            if si == self.pivot or self.scaled(et - self.ce) >= self.pt - self.cs:
                self.publish()
            elif not self.full():
                saved = list(self.cur)
                while True:
                    vt = [self.head(i) if self.cur[i] < len(self.msgs[i])
                          else max(self.msgs[i][self.cur[i] - 1] + self.bounds[i], self.pt)
                          for i in range(self.n)]
                    vsi, vst, _, vet = self.bounds_of(vt)
                    if self.scaled(vet - self.ce) >= self.pt - self.cs:
                        self.publish()
                        break
                    if self.scaled(vet - self.ce) < vst - self.cs:
                        self.cur = saved
                        break
                    self.cur[vsi] += 1


def make_streams(rng, n, quantum_ms=0):
    """Per topic: a rate, jitter and random losses; stamps in ns, strictly increasing per topic.

    ``quantum_ms`` rounds stamps to a grid so that equal stamps across topics (ties) are common.
    """
    streams = []
    for _ in range(n):
        period = rng.uniform(30, 120) * MS
        count = int(rng.integers(20, 60))
        t = np.cumsum(period + rng.normal(0, period * 0.15, count).clip(-0.5 * period, None))
        t += rng.uniform(0, 200) * MS
        if quantum_ms:
            t = np.unique(np.round(t / (quantum_ms * MS)) * quantum_ms * MS)
        keep = rng.random(len(t)) > 0.1
        streams.append([int(x) for x in t[keep]])
    return streams


def interleave(rng, streams, max_lag_ms):
    """One arrival order: per-topic order kept, each message delayed by a random transport lag."""
    events = []
    for topic, stamps in enumerate(streams):
        lag = (rng.uniform(0, max_lag_ms, len(stamps)) * MS).astype(np.int64)
        # A topic never overtakes itself: arrivals strictly increase within a topic.
        arrival = np.maximum.accumulate(np.asarray(stamps) + lag) + np.arange(len(stamps))
        events += [(a, topic, s) for a, s in zip(arrival, stamps)]
    rng.shuffle(events)  # ties in arrival are broken at random too
    events.sort(key=lambda e: e[0])
    return [(topic, s) for _, topic, s in events]


def run_ours(n, queue, order, **kw):
    sync = ApproximateTimeSync(n, queue, **kw)
    out = []
    for topic, stamp in order:
        out += [tuple(m.stamp_ns for m in s) for s in sync.add(topic, stamp, stamp)]
    c = sync.counters
    held = sync.held()
    for i in range(n):  # nothing vanishes unaccounted
        assert c.received[i] == c.emitted[i] + c.unmatched[i] + held[i]
    return out


def run_ref(n, queue, order, **kw):
    ref = ReferenceApproxTime(n, queue, **kw)
    out = []
    for topic, stamp in order:
        out += ref.add(topic, stamp)
    return out


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("n", [2, 3, 4])
def test_deep_queue_output_independent_of_interleaving(seed, n):
    rng = np.random.default_rng(seed)
    streams = make_streams(rng, n, quantum_ms=20 if seed % 4 == 3 else 0)
    kw = {"max_interval_ns": int(rng.uniform(40, 100) * MS)} if seed % 2 else {}
    # What is still undecided when input stops depends on which topic spoke last; a closing message
    # per topic, far later, settles it so that whole outputs can be compared.
    last = max(st[-1] for st in streams)
    closing = [(t, last + (10 + t) * 1000 * MS) for t in range(n)]
    in_time_order = sorted(((t, s) for t, st in enumerate(streams) for s in st), key=lambda e: e[1])
    expected = run_ours(n, 1000, in_time_order + closing, **kw)
    assert len(expected) >= 3
    for _ in range(5):
        order = interleave(rng, streams, max_lag_ms=400)
        assert run_ours(n, 1000, order + closing, **kw) == expected


def _ref_kwargs(kw):
    return {"age_penalty": kw.get("age_penalty", 0.1), "max_interval": kw.get("max_interval_ns"),
            "bounds": kw.get("inter_message_lower_bounds_ns")}


def _shallow_case(seed, n):
    rng = np.random.default_rng(1000 + 37 * n + seed)
    streams = make_streams(rng, n, quantum_ms=20 if seed % 2 else 0)
    queue = int(rng.integers(1, 5)) + n - 2
    kw = {}
    if seed % 3 == 1:
        kw["max_interval_ns"] = int(rng.uniform(30, 80) * MS)
    if seed % 3 == 2:
        kw["inter_message_lower_bounds_ns"] = [int(rng.uniform(0, 25) * MS) for _ in range(n)]
        kw["age_penalty"] = float(rng.choice([0.0, 0.1, 0.5]))
    orders = [interleave(rng, streams, max_lag_ms=150) for _ in range(6)]
    return queue, kw, orders


@pytest.mark.parametrize("seed", range(15))
@pytest.mark.parametrize("n", [2, 3, 4])
def test_shallow_queue_drops_like_message_filters(seed, n):
    queue, kw, orders = _shallow_case(seed, n)
    emitted = 0
    for order in orders:
        ours = run_ours(n, queue, order, **kw)
        assert ours == run_ref(n, queue, order, **_ref_kwargs(kw))
        emitted += len(ours)
    assert emitted > 0


@pytest.mark.parametrize("n", [2, 3, 4])
def test_shallow_queue_output_depends_on_interleaving(n):
    # With queues too short for the arrival skew, different interleavings drop different messages.
    differing = 0
    for seed in range(15):
        queue, kw, orders = _shallow_case(seed, n)
        differing += len({tuple(run_ours(n, queue, o, **kw)) for o in orders}) > 1
    assert differing >= 5


@pytest.mark.parametrize("seed", range(6))
def test_deep_queue_with_bounds_matches_reference(seed):
    rng = np.random.default_rng(2000 + seed)
    n = 2 + seed % 3
    streams = make_streams(rng, n)
    kw = {"inter_message_lower_bounds_ns": [int(rng.uniform(0, 25) * MS) for _ in range(n)],
          "max_interval_ns": int(rng.uniform(15, 60) * MS)}
    order = interleave(rng, streams, max_lag_ms=200)
    assert run_ours(n, 100, order, **kw) == run_ref(n, 100, order, **_ref_kwargs(kw))


def test_reference_agrees_with_message_filters_cases():
    # The reference model itself reproduces the C++ test file's DroppedMessages expectations.
    order = [(0, 0), (1, 1), (1, 3), (0, 4), (1, 7), (0, 8), (0, 10), (1, 11), (0, 13), (1, 14)]
    assert run_ref(2, 1, order) == [(4, 3), (10, 11)]
    assert run_ref(2, 2, order) == [(0, 1), (4, 3), (8, 7), (10, 11)]

"""Every case of ros2/message_filters test/test_approximate_time_policy.cpp, same inputs, same outputs.

Stamps there are whole seconds; here they are the same instants in nanoseconds.
"""

import pytest

from services.sync.policy import ApproximateTimeSync

S = 1_000_000_000


def run(n_topics, queue_size, inputs, **kw):
    """Feed (seconds, topic) pairs in order; return emitted sets as tuples of seconds."""
    sync = ApproximateTimeSync(n_topics, queue_size, **kw)
    out = []
    for sec, topic in inputs:
        for s in sync.add(topic, int(sec * S), (sec, topic)):
            assert all(m.message[1] == i for i, m in enumerate(s))
            out.append(tuple(m.stamp_ns / S for m in s))
    return out


def test_exact_match():
    inputs = [(0, 0), (0, 1), (3, 0), (3, 1), (6, 0), (6, 1)]
    assert run(2, 10, inputs) == [(0, 0), (3, 3), (6, 6)]


def test_perfect_match():
    inputs = [(0, 0), (1, 1), (3, 0), (4, 1), (6, 0), (7, 1)]
    assert run(2, 10, inputs) == [(0, 1), (3, 4)]


def test_imperfect_match():
    inputs = [(0, 0), (1, 1), (2, 0), (3, 0), (5, 1), (6, 0), (7, 1)]
    assert run(2, 10, inputs) == [(0, 1), (6, 5)]


def test_acceleration():
    inputs = [(0, 0), (7, 1), (12, 0), (15, 1), (17, 0), (18, 1)]
    assert run(2, 10, inputs) == [(12, 7), (17, 18)]


DROPPED_INPUT = [(0, 0), (1, 1), (3, 1), (4, 0), (7, 1), (8, 0), (10, 0), (11, 1), (13, 0), (14, 1)]


def test_dropped_messages_queue_1():
    assert run(2, 1, DROPPED_INPUT) == [(4, 3), (10, 11)]


def test_dropped_messages_queue_2():
    assert run(2, 2, DROPPED_INPUT) == [(0, 1), (4, 3), (8, 7), (10, 11)]


def test_long_queue():
    inputs = [(t, 0) for t in range(9)] + [(3, 1)] + [(t, 0) for t in (9, 10, 11, 12)] + [(10, 1), (13, 0)]
    assert run(2, 5, inputs) == [(10, 10)]


def test_double_publish():
    # The arrival of b completes both sets at once: (a, A), then (b, B), from the same add call.
    inputs = [(0, 0), (1, 1), (3, 1), (3, 0)]
    sync = ApproximateTimeSync(2, 10)
    emitted = [sync.add(t, sec * S) for sec, t in inputs]
    assert [len(e) for e in emitted] == [0, 0, 0, 2]
    assert [tuple(m.stamp_ns // S for m in s) for s in emitted[3]] == [(0, 1), (3, 3)]


def test_four_topics():
    inputs = [(0, 0), (1, 1), (2, 2), (3, 3), (5, 0), (5, 3), (6, 1), (6, 2), (8, 0), (9, 1),
              (10, 2), (11, 3), (10, 0), (13, 0), (14, 1)]
    assert run(4, 10, inputs) == [(0, 1, 2, 3), (5, 6, 6, 5), (10, 9, 10, 11)]


def test_early_publish():
    inputs = [(0, 0), (1, 1), (2, 2), (3, 3), (7, 0)]
    assert run(4, 10, inputs) == [(0, 1, 2, 3)]


RATE_INPUT = [(0, 0), (1, 1), (3, 0), (4, 1), (6, 0), (7, 1)]


@pytest.mark.parametrize(
    "bound_s, expected",
    [(1.5, [(0, 1), (3, 4)]), (2.0, [(0, 1), (3, 4), (6, 7)])],
)
def test_rate_bound(bound_s, expected):
    # setInterMessageLowerBound(0, s * 1.5): Duration(1 s) * 1.5
    assert run(2, 10, RATE_INPUT, inter_message_lower_bounds_ns=[int(bound_s * S), 0]) == expected


def test_rate_bound_is_what_publishes_early():
    # Without a bound the last pair (6, 7) cannot be proven optimal yet: it is held back.
    assert run(2, 10, RATE_INPUT) == [(0, 1), (3, 4)]

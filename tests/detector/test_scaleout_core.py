"""The scale-out rule (services/detector/dispatch.py) without Zenoh: instances that join, leave,
crash and learn of it late, over seeded streams; every frame past the cold start detected once."""

from collections import Counter

import numpy as np
import pytest

from services.detector.dispatch import Shard

MS = 1_000_000
PERIOD = 100 * MS  # 10 Hz frames
GRACE = 500 * MS


class World:
    """Instances seeing one frame stream; each polls its peers every ``poll_every`` frames.

    ``work[name]`` is the frame an instance is detecting (published after ``latency`` frames);
    ``done`` counts how often each frame id was published.
    """

    def __init__(self, latency=1, poll_every=1, seed=0):
        self.shards: dict[str, Shard] = {}
        self.alive: set[str] = set()
        self.work: dict[str, list[tuple[int, int, int]]] = {}  # name -> [(due_fid, fid, stamp)]
        self.done: Counter = Counter()
        self.latency = latency
        self.poll_every = poll_every
        self.late: dict[str, int] = {}  # name -> extra frames before its next poll
        self.hung: set[str] = set()  # token still there; sees, publishes and answers nothing
        self.rng = np.random.default_rng(seed)
        self.fid = 0

    def start(self, name, share=1.0):
        self.shards[name] = Shard(name, share=share, join_grace_ns=GRACE, leave_grace_ns=GRACE, ring=16)
        self.alive.add(name)
        self.work[name] = []

    def stop(self, name):
        self.shards[name].begin_leave()

    def crash(self, name):
        self.alive.discard(name)
        self.work[name] = []  # its frame in hand is lost with it
        del self.shards[name]

    def publish(self, name, fid, stamp):
        self.done[fid] += 1
        for s in self.shards.values():
            s.on_ack(fid, stamp, name)

    def poll(self, name):
        s = self.shards[name]
        infos = {n: o.announce() for n, o in self.shards.items() if n in self.alive and n not in self.hung}
        for h in s.update_peers(set(self.alive), infos):
            self.work[name].append((self.fid + self.latency, h.fid, h.stamp_ns))

    def step(self):
        fid, stamp = self.fid, self.fid * PERIOD
        order = [n for n in self.shards if n not in self.hung]
        self.rng.shuffle(order)  # arrival order at the instances differs from frame to frame
        for name in order:
            s = self.shards[name]
            if s.on_frame(fid, stamp).mine:
                self.work[name].append((fid + self.latency, fid, stamp))
        for name in order:
            for item in [w for w in self.work[name] if w[0] <= fid]:
                self.work[name].remove(item)
                self.publish(name, item[1], item[2])
        for name in list(order):
            s = self.shards[name]
            if s.done_leaving() and not self.work[name]:
                self.alive.discard(name)  # a graceful exit: its token goes after its last publish
                del self.shards[name]
        for name in [n for n in order if n in self.shards]:  # a hung one polls nothing
            if self.late.get(name, 0) > 0:
                self.late[name] -= 1
            elif fid % self.poll_every == 0:
                self.poll(name)
        self.fid += 1

    def run(self, n):
        for _ in range(n):
            self.step()


def test_same_table_owns_each_frame_once_and_splits_it_evenly():
    shards = [Shard(n, join_grace_ns=0) for n in ("a", "b", "c")]
    for s in shards:
        s.on_frame(0, 0)
    infos = {s.me: s.announce() for s in shards}
    for s in shards:
        s.update_peers({"a", "b", "c"}, infos)
    owners = Counter()
    for fid in range(1, 3001):
        mine = [s.me for s in shards if s.on_frame(fid, fid * PERIOD).mine]
        assert len(mine) == 1
        owners[mine[0]] += 1
    assert all(900 < v < 1100 for v in owners.values()), owners


def test_cold_start_waits_the_grace_then_one_instance_takes_everything():
    w = World()
    w.start("a")
    w.run(30)
    first = GRACE // PERIOD  # frames before the join stamp belong to nobody
    assert set(w.done) == set(range(first, 30 - w.latency)) and max(w.done.values()) == 1
    assert w.shards["a"].counts["joining"] == first


@pytest.mark.parametrize("seed", range(4))
def test_join_leave_crash_restart_every_frame_once(seed):
    w = World(latency=2, seed=seed)
    w.start("a")
    w.run(20)
    w.start("b")  # joins a running instance
    w.run(40)
    w.start("c")
    w.run(30)
    w.stop("a")  # graceful leave
    w.run(30)
    w.crash("b")  # dies with a frame in hand
    w.run(30)
    w.start("b")  # restarted under the same name
    w.run(40)
    first = GRACE // PERIOD
    last = w.fid - 1 - w.latency
    assert [f for f in range(first, last) if w.done[f] == 0] == []
    assert [f for f, n in w.done.items() if n > 1] == []
    assert w.shards["c"].counts["crashed_peers"] == 1


def test_a_crash_is_covered_by_takeover_of_the_frames_in_hand():
    w = World(latency=3, seed=1)
    w.start("a")
    w.start("b")
    w.run(40)
    in_hand = [fid for _, fid, _ in w.work["b"]]
    assert in_hand  # b is working on something when it dies
    w.crash("b")
    w.run(10)
    assert all(w.done[f] == 1 for f in in_hand)
    assert w.shards["a"].counts["takeover"] >= len(in_hand)


def test_a_peer_that_learns_of_a_leave_late_still_agrees():
    # With rendezvous hashing only the leaver's frames move, so a late learner takes them over
    # from its hold ring and disagrees with nobody about any other frame.
    w = World(latency=1, seed=2)
    for n in ("a", "b", "c"):
        w.start(n)
    w.run(30)
    w.late["c"] = 18  # c does not poll for 1.8 s, far longer than the leave grace
    w.stop("a")
    w.run(40)
    first = GRACE // PERIOD
    assert [f for f in range(first, w.fid - 2) if w.done[f] != 1] == []
    assert w.shards["c"].counts["takeover"] > 0


def test_bad_peer_info_is_counted_and_ignored():
    s = Shard("a", join_grace_ns=0)
    s.on_frame(0, 0)
    s.update_peers({"b"}, {"b": {"join_ns": "soon", "leave_ns": None}})
    assert s.counts["bad_peer_info"] == 1 and "b" not in s.members
    assert all(s.on_frame(f, f * PERIOD).mine for f in range(1, 20))


def test_leave_before_any_frame_covers_nothing():
    s = Shard("a")
    assert s.begin_leave() == GRACE
    assert not s.on_frame(3, 100).mine and s.owner(3, 100) is None


def test_an_instance_alone_at_start_detects_from_the_first_frame_and_a_newcomer_still_waits():
    a = Shard("a", join_grace_ns=GRACE, alone=True)
    assert a.on_frame(0, 0).mine
    b = Shard("b", join_grace_ns=GRACE)  # started later: it saw a, so it is not alone
    b.update_peers({"a"}, {"a": a.announce()})
    for fid in range(1, 30):
        stamp = fid * PERIOD
        da, db = a.on_frame(fid, stamp), b.on_frame(fid, stamp)
        for s in (a, b):  # each sees what the other published
            s.on_ack(fid, stamp, "a" if da.mine else "b")
        a.update_peers({"b"}, {"b": b.announce()})
        assert da.mine != db.mine
        assert db.mine is False or stamp >= PERIOD + GRACE


def test_instances_whose_tokens_blink_out_take_each_other_back():
    """A router restart: every token vanishes for a poll and comes back with the same join stamps.
    Each instance closed the other as crashed and kept it closed (its join was not after its
    close), so both detected every frame from then on. Back as they announce themselves, each frame
    has one detector again once both have polled."""
    w = World()
    for name in ("a", "b", "c"):
        w.start(name)
    w.run(30)
    alive = set(w.alive)
    w.alive.clear()
    for name in list(w.shards):  # the poll during the blip: nobody's token is there
        w.poll(name)
    w.alive |= alive
    w.run(3)  # a poll each, back with the same stamps
    first = w.fid
    w.run(100)
    after = [w.done[f] for f in range(first, w.fid - 2)]
    assert after and set(after) == {1}, Counter(after)
    assert all(s.counts["rejoined_peers"] == 2 for s in w.shards.values())


def test_an_instance_gone_before_its_leave_stamp_leaves_nothing_behind():
    """One frame stamped 30 s ahead (within what the service accepts) put a leaver's stamp 30.5 s
    out; it exits after its grace all the same, and the frames up to that stamp stayed its own:
    detected by nobody. Gone, it is closed at its last published frame, and the rest is taken over."""
    w = World()
    for name in ("a", "b"):
        w.start(name)
    w.run(20)
    for s in w.shards.values():
        s.on_frame(10**9, w.fid * PERIOD + 30_000 * MS)
    w.stop("b")
    assert w.shards["b"].mine.leave_ns > w.fid * PERIOD + 30_000 * MS
    w.run(5)  # b detects its share for a while, then exits with its leave stamp far ahead
    w.alive.discard("b")
    del w.shards["b"]
    w.run(40)
    after = [w.done[f] for f in range(20, w.fid - 2)]
    assert set(after) == {1}, Counter(after)


@pytest.mark.parametrize("seed", range(3))
def test_a_hung_peer_whose_token_stays_is_covered_and_taken_back_when_it_publishes_again(seed):
    """A hung process keeps its token until the router's lease ends. Its frames were detected by
    nobody all that time; now the others close it once it has published nothing for stall_frames
    arrivals, take over what they held of it, and take it back at its first publish."""
    w = World(latency=2, seed=seed)
    for name in ("a", "b", "c"):
        w.start(name)
    w.run(30)
    w.hung.add("b")
    in_hand = [fid for _, fid, _ in w.work["b"]]  # published when it comes back: also taken over
    w.run(40)
    w.hung.discard("b")
    back = w.fid
    w.run(40)
    missing = [f for f in range(GRACE // PERIOD, w.fid - 3) if w.done[f] == 0]
    assert missing == []
    twice = [f for f, n in w.done.items() if n > 1]
    assert all(f in in_hand or back - 1 <= f <= back + w.latency for f in twice), (back, in_hand, twice)
    for name in ("a", "c"):
        counts = w.shards[name].counts
        assert counts["stalled_peers"] == 1 and counts["resumed_peers"] == 1, counts
    first = w.fid
    w.run(40)  # and once it is back, each frame has one detector again
    assert {w.done[f] for f in range(first, w.fid - 3)} == {1}


@pytest.mark.parametrize("periods", [3, 6, 9, 12])
def test_a_peer_that_skips_frames_under_load_is_taken_for_hung_only_past_stall_frames(periods):
    """A busy peer detects its newest frame every ``periods`` frame periods and skips the rest. The
    first rule (nothing published as new as a held frame) took it for hung from 6 periods on, at
    10 Hz an inference of 0.6 s, and the takeovers that followed cost frames; it publishes something
    every inference, so only an inference of stall_frames (10) periods or more looks hung."""
    a, b = Shard("a", join_grace_ns=0), Shard("b", join_grace_ns=0)
    for s in (a, b):
        s.on_frame(0, 0)
    for s, o in ((a, b), (b, a)):
        s.update_peers({o.me}, {o.me: o.announce()})
    skipped, newest, busy, done_at = 0, None, None, 0  # b's slot, the frame its inference is on, when it ends
    for fid in range(1, 400):
        stamp = fid * PERIOD
        da, db = a.on_frame(fid, stamp), b.on_frame(fid, stamp)
        assert da.mine != db.mine or (a.counts["stalled_peers"] and periods >= a.stall_frames)
        if db.mine:
            skipped += newest is not None  # the slot had one waiting: overwritten
            newest = fid
        if busy is not None and fid >= done_at:  # an inference ends: b publishes its frame
            a.on_ack(busy, busy * PERIOD, "b")
            busy = None
        if busy is None and newest is not None:  # and starts on the newest in its slot
            busy, newest, done_at = newest, None, fid + periods
        a.update_peers({"b"}, {"b": b.announce()})
    if periods < a.stall_frames:
        assert a.counts["stalled_peers"] == 0
        # what b skipped left a's hold ring with no detections seen: counted (bar those still held)
        assert skipped - a.held() <= a.counts["held_expired"] <= skipped
    else:
        assert a.counts["stalled_peers"] > 0 and a.counts["resumed_peers"] > 0


def test_a_frame_stamped_far_ahead_hides_no_hang_and_no_crash():
    """Its owner published one frame stamped 30 s ahead. The first stall rule compared held frames'
    stamps with that one and never saw the owner hang; a crash closed it at the far stamp, which kept
    the next 30 s of its share its own, detected by nobody."""
    for end in ("hang", "crash"):
        w = World(seed=3)
        for name in ("a", "b", "c"):
            w.start(name)
        w.run(20)
        far = next(f for f in range(10**9, 10**9 + 100) if w.shards["b"].owner(f, w.fid * PERIOD + 30_000 * MS) == "b")
        for s in w.shards.values():
            s.on_frame(far, w.fid * PERIOD + 30_000 * MS)
        w.publish("b", far, w.fid * PERIOD + 30_000 * MS)
        w.run(5)
        if end == "hang":
            w.hung.add("b")
        else:
            w.crash("b")
        first = w.fid
        w.run(40)
        assert [f for f in range(first, w.fid - 2) if w.done[f] == 0] == [], end
        key = "stalled_peers" if end == "hang" else "crashed_peers"
        assert w.shards["a"].counts[key] == 1 and w.shards["c"].counts[key] == 1, end


def test_a_leaver_that_hangs_before_its_first_publish_is_closed_before_its_join():
    """It joined, was told to stop, and hung in its first inference. Closed at its leave stamp (it
    had no publish to close it at), its frames up to that stamp were detected by nobody."""
    w = World(seed=4)
    w.start("a")
    w.run(20)
    w.start("b")
    w.run(2)  # b's join stamp is known, 3 frames ahead
    w.stop("b")  # its leave stamp 5 frames ahead: it covers the frames in between
    w.run(1)  # a learns the leave stamp
    assert w.shards["a"].members["b"].leave_ns is not None and not w.done.get(w.fid - 1)
    w.hung.add("b")
    first = w.fid - 1
    w.run(30)
    assert [f for f in range(first, w.fid - 2) if w.done[f] == 0] == []
    assert (w.shards["a"].members["b"].join_ns, w.shards["a"].members["b"].leave_ns) == (None, -1)


def test_dead_peers_are_forgotten_a_minute_after_they_left():
    a = Shard("a", join_grace_ns=0, alone=True)
    b = Shard("b", join_grace_ns=0)
    a.on_frame(0, 0)
    b.on_frame(0, 0)
    a.update_peers({"b"}, {"b": b.announce()})
    a.on_ack(0, 0, "b")
    a.update_peers(set(), {})  # b crashed
    assert "b" in a.members and a.counts["crashed_peers"] == 1
    a.on_frame(1, 59_000 * MS)
    a.update_peers(set(), {})
    assert "b" in a.members  # its close is 59 s back: kept
    a.on_frame(2, 61_000 * MS)
    a.update_peers(set(), {})
    assert set(a.members) == {"a"} and a.counts["forgotten_peers"] == 1
    a.update_peers({"b"}, {"b": {"join_ns": 62_000 * MS, "leave_ns": None}})  # the name comes back
    assert a.members["b"].join_ns == 62_000 * MS


def _owners(shares: dict[str, float], frames: int = 6000) -> Counter:
    shards = [Shard(n, share=w, join_grace_ns=0) for n, w in shares.items()]
    for s in shards:
        s.on_frame(0, 0)
    infos = {s.me: s.announce() for s in shards}
    for s in shards:
        s.update_peers(set(shares), infos)
    owners = Counter()
    for fid in range(1, frames + 1):
        mine = [s.me for s in shards if s.on_frame(fid, fid * PERIOD).mine]
        assert len(mine) == 1
        owners[mine[0]] += 1
    return owners


def test_announced_shares_split_the_frames_in_proportion():
    """A GPU detector beside CPU ones takes more of the frames: each instance owns its share,
    relative to the others', and every frame still has one owner."""
    owners = _owners({"gpu": 4.0, "cpu1": 1.0, "cpu2": 1.0})
    assert abs(owners["gpu"] / 6000 - 4 / 6) < 0.03 and all(abs(owners[c] / 6000 - 1 / 6) < 0.02
                                                           for c in ("cpu1", "cpu2")), owners


def test_equal_shares_give_the_owners_the_hash_alone_gave():
    """Instances that do not set a share keep the ownership they had before shares existed (an
    instance of the older code, which announces none, agrees with them frame for frame)."""
    from services.detector.dispatch import _weight

    a, b, c = (Shard(n, join_grace_ns=0) for n in "abc")
    for s in (a, b, c):
        s.on_frame(0, 0)
    old = {"join_ns": 0, "leave_ns": None}  # no share in it
    a.update_peers({"b", "c"}, {"b": b.announce(), "c": old})
    for fid in range(1, 2000):
        assert a.owner(fid, fid * PERIOD) == max("abc", key=lambda n: (_weight(fid, n), n))


def test_beside_an_instance_of_older_code_everyone_ranks_by_the_hash():
    """Older code announces no share and ranks by the hash alone: a new instance at share 4 beside
    it detected 30 % of the frames twice, one at 0.25 lost 30 % for good (a review's repro). While
    a covering member announced none, every new instance ranks as the old one does."""
    from services.detector.dispatch import _weight

    for mine in (4.0, 0.25):
        a = Shard("a", share=mine, join_grace_ns=0)
        a.on_frame(0, 0)
        a.update_peers({"old"}, {"old": {"join_ns": 0, "leave_ns": None}})
        assert a.members["old"].share is None
        assert all(a.owner(f, f * PERIOD) == max(("a", "old"), key=lambda n: (_weight(f, n), n))
                   for f in range(1, 3000))


def test_the_score_of_the_top_hash_is_finite():
    """With the top 53 bits, u rounded to 1.0 for the highest hashes and the score divided by zero
    (every instance on that frame at once)."""
    from services.detector.dispatch import _score

    assert 0 < _score((1 << 64) - 1, 1.0) < float("inf") and 0 < _score(0, 1000.0) < float("inf")


@pytest.mark.parametrize("share", ["4", -1, 0, float("inf"), float("nan"), True, None, 1001, 1e308])
def test_a_share_that_is_no_positive_number_is_counted_and_ignored(share):
    s = Shard("a", join_grace_ns=0)
    s.on_frame(0, 0)
    s.update_peers({"b"}, {"b": {"join_ns": 0, "leave_ns": None, "share": share}})
    assert s.counts["bad_peer_info"] == 1 and "b" not in s.members
    with pytest.raises(ValueError, match="a positive, finite number"):
        Shard("x", share=share if not isinstance(share, str) else 0)


@pytest.mark.parametrize("seed", range(2))
def test_join_leave_crash_with_unequal_shares_every_frame_once(seed):
    w = World(latency=2, seed=seed)
    w.start("a", 3.0)
    w.run(20)
    w.start("b", 1.0)
    w.run(40)
    w.start("c", 0.5)
    w.run(30)
    w.stop("a")
    w.run(30)
    w.crash("b")
    w.run(30)
    w.start("b", 2.0)  # restarted with another share
    w.run(10)
    assert w.shards["c"].members["b"].share == 2.0
    back = w.fid
    w.run(200)
    first = GRACE // PERIOD
    last = w.fid - 1 - w.latency
    assert [f for f in range(first, last) if w.done[f] == 0] == []
    assert [f for f, n in w.done.items() if n > 1] == []
    # and the shares take effect: b (2) and c (0.5) split what came after b was back 4 : 1
    mine_b = sum(w.shards["b"].owner(f, f * PERIOD) == "b" for f in range(back, last))
    assert abs(mine_b / (last - back) - 0.8) < 0.08, mine_b / (last - back)


@pytest.mark.parametrize("alone", [True, False])
def test_a_first_frame_stamped_far_ahead_does_not_keep_a_newcomer_watching(alone):
    """Its join stamp was that frame's stamp + the grace: 30 s of watching, its share of the frames
    left to peers that knew its join stamp as 30 s ahead too (or, alone, nobody's at all)."""
    w = World()
    if not alone:
        w.start("a")
        w.run(20)
    w.start("b")
    w.shards["b"].alone = alone
    far = w.fid * PERIOD + 30_000 * MS
    for s in w.shards.values():
        s.on_frame(10**9, far)
    assert w.shards["b"].mine.join_ns == far + (0 if alone else GRACE)
    w.run(1)
    assert w.shards["b"].mine.join_ns == (w.fid - 1) * PERIOD + (0 if alone else GRACE)
    first = w.fid + (0 if alone else GRACE // PERIOD)
    w.run(60)
    assert [f for f in range(first, w.fid - 2) if w.done[f] != 1] == []
    assert sum(w.shards["b"].owner(f, f * PERIOD) == "b" for f in range(first, w.fid)) > (20 if not alone else 50)


def test_frames_a_peer_took_over_are_taken_over_again_when_it_dies_after_a_later_publish():
    """A dies with frames in hand; C takes two of them over, publishes a later frame of its own
    first (its own newest come first), then dies too: it is closed at that later stamp, and its two
    takeovers, older, were still its own under the table. They go to the next in line."""
    names = ["A", "B", "C"]
    sh = {n: Shard(n, join_grace_ns=0, leave_grace_ns=GRACE, ring=16, alone=True) for n in names}
    done = Counter()

    def poll(alive):
        infos = {n: sh[n].announce() for n in alive}
        return {n: sh[n].update_peers(set(alive), infos) for n in alive}

    def ack(fid, stamp, who):
        done[fid] += 1
        for s in sh.values():
            s.on_ack(fid, stamp, who)

    for n in names:
        sh[n].on_frame(0, 0)
    poll(names)
    owners = {}
    for fid in range(1, 12):
        for n in names:
            if sh[n].on_frame(fid, fid * PERIOD).mine:
                owners[fid] = n
        if owners[fid] != "A":  # A is stuck on its first frame and dies without publishing
            ack(fid, fid * PERIOD, owners[fid])
    take = poll(["B", "C"])
    assert sorted(h.fid for t in take.values() for h in t) == sorted(f for f, n in owners.items() if n == "A")
    assert take["C"], "the seed must give C some of A's frames"
    fid = 12
    while True:  # C publishes a frame of its own, newer than its takeovers, then dies
        ds = {n: sh[n].on_frame(fid, fid * PERIOD) for n in ("B", "C")}
        own = next(n for n, d in ds.items() if d.mine)
        ack(fid, fid * PERIOD, own)
        if own == "C":
            break
        fid += 1
    for h in take["B"]:
        ack(h.fid, h.stamp_ns, "B")
    del sh["C"]
    again = sh["B"].update_peers({"B"}, {"B": sh["B"].announce()})
    assert sorted(h.fid for h in again) == sorted(h.fid for h in take["C"])
    for h in again:
        ack(h.fid, h.stamp_ns, "B")
    assert all(done[f] == 1 for f in range(1, fid + 1)), done

"""Scale-out of the detector: which instance detects which frame (pure: no Zenoh, no clock).

Mechanism: every instance receives every frame and decides on its own, deterministically, whether
the frame is its to detect. The owner of frame ``fid`` with stamp ``s`` is

    members(s) = instances with join_ns <= s and (leave_ns is None or s <= leave_ns)
    owner      = the member m of members(s) with the highest score(fid, m)   (rendezvous hashing)
    score      = share(m) / -ln(u(fid, m)),  u a uniform (0, 1) hash of the pair

Each instance announces its ``share`` (1 unless set: a GPU detector beside CPU ones may take 4),
and owns that share of the frames relative to the others. Where the covering members' shares are
all equal, or one of them announced none (an instance of older code, which ranks by the hash
alone), the owner is the member with the highest hash: exact integers, the same everywhere.

Rendezvous hashing rather than ``fid % n`` because a change of the member set then moves only the
frames of the member that came or went: an instance that learns of a departure late still agrees
with everyone on every other frame. The rule is a function of the frame (its id and its stamp,
which every instance sees alike) and of a small table of (join_ns, leave_ns) per instance, so two
instances that hold the same table never both detect a frame and never both leave it. The table travels through what the
service runner already gives every instance: the liveliness token says who is alive, and the status
queryable carries each instance's own ``join_ns`` / ``leave_ns`` (``Shard.announce``).

Handover rules, all in frame-stamp time so they do not depend on when a message happens to arrive:

* join: a new instance picks ``join_ns = stamp of the first frame it sees + join_grace_ns`` (brought
  forward by a later frame stamped earlier: a first frame stamped far ahead). Until then it only
  watches. The grace is much longer than the status poll period, so every peer knows
  the newcomer's join stamp before any frame it would own arrives. An instance that finds no other
  detector at start (``alone``) joins at its first frame: whoever starts after it sees it.
* graceful leave: on stop an instance picks ``leave_ns = newest stamp seen + leave_grace_ns``,
  announces it, keeps detecting its frames up to that stamp, then exits.
* crash: when a token vanishes without a leave stamp, peers set ``leave_ns`` to the last frame that
  instance was seen to publish (acks come from the detections key, the same for every peer).
* stall: a peer whose token is still there but that publishes nothing (a hung process, a stuck
  GPU: its token lasts until the router's lease ends, seconds later) is closed at its last
  published frame as if it had crashed, once it has published nothing at all for ``stall_frames``
  frame arrivals since a frame of its own came. A busy peer that skips frames still publishes one
  every inference, so only an inference longer than ``stall_frames`` frame periods looks hung. Its
  next publish makes it a member again with the stamps it announces (``resumed_peers``); the
  frames it comes back to are detected twice, never lost. Counted in arrivals, not stamps, so that
  one frame stamped far ahead changes nothing.
* takeover: each instance keeps the last few frames it did not own and watches the detections
  key for them. Whenever the table changes, frames that were someone else's, are now its own and
  carry no detections yet are taken over. That covers a peer that learned of a change late and a
  peer that died with work in hand. A held frame pushed out of the ring without any detections
  seen for it is counted (``held_expired``).
* dead names are forgotten once their leave stamp is ``forget_ns`` behind the newest frame: an
  ``instance=auto`` name (``<hostname>-<pid>``) is new for every new container and for a process
  ``cabbage up`` restarts. A container restarted in place mostly keeps its hostname and pid, and
  comes back under its old name: a rejoin.

Why not a dispatcher with queryables: a dispatcher is one more process that every frame crosses
twice (a 300 KB JPEG hop), a single point of failure, and its own scale-out problem; here nothing
is added to the data path and any instance may stop or start.
"""

from __future__ import annotations

import math
import zlib
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any


class ShardInfoError(ValueError):
    """A peer's announced shard state is unusable; names the peer and the reason."""

    def __init__(self, peer: str, reason: str) -> None:
        super().__init__(f"detector instance {peer!r}: {reason}")
        self.peer, self.reason = peer, reason


@dataclass
class Member:
    """What one instance knows about an instance (itself included)."""

    join_ns: int | None = None
    leave_ns: int | None = None
    share: float | None = 1.0  # of the frames, relative to the other members' (None: not announced)
    alive: bool = True
    stalled: bool = False  # closed for publishing nothing while its token stays
    announced: tuple[int | None, int | None] = (None, None)  # (join_ns, leave_ns) before the stall

    def covers(self, stamp_ns: int) -> bool:
        return (self.join_ns is not None and self.join_ns <= stamp_ns
                and (self.leave_ns is None or stamp_ns <= self.leave_ns))


@dataclass
class Held:
    """A frame an instance saw but did not own: kept briefly in case it has to be taken over."""

    fid: int
    stamp_ns: int
    payload: Any
    owner: str | None
    arrival: int = 0  # how many frames this instance had seen when this one arrived


@dataclass
class Decision:
    """What to do with one arriving frame."""

    mine: bool
    owner: str | None  # None: nobody covers the frame's stamp (no instance has joined yet)
    reason: str = ""  # mine / other / joining / leaving / done


@dataclass
class Shard:
    """One instance's view of the shard table, and its decisions.

    ``me`` is this instance's name. All times are frame stamps in ns (host clock of the sync stage).
    ``ring`` bounds the frames held for takeover.
    """

    me: str
    share: float = 1.0  # this instance's share of the frames, relative to the others' (announced)
    join_grace_ns: int = 500_000_000
    leave_grace_ns: int = 500_000_000
    ring: int = 16
    stall_frames: int = 10
    forget_ns: int = 60_000_000_000
    members: dict[str, Member] = field(default_factory=dict)
    newest_ns: int | None = None
    alone: bool = False  # no peer at start: join at the first frame, without the grace
    counts: dict[str, int] = field(default_factory=lambda: {"mine": 0, "other": 0, "joining": 0, "takeover": 0,
                                                            "crashed_peers": 0, "rejoined_peers": 0,
                                                            "stalled_peers": 0, "resumed_peers": 0,
                                                            "held_expired": 0, "forgotten_peers": 0,
                                                            "bad_peer_info": 0})

    def __post_init__(self) -> None:
        if not _is_share(self.share):
            raise ValueError(f"share={self.share!r}: a positive, finite number up to {MAX_SHARE:g}")
        self.members.setdefault(self.me, Member(share=float(self.share)))
        self._held: OrderedDict[int, Held] = OrderedDict()
        self._acked: OrderedDict[int, None] = OrderedDict()
        self._started: OrderedDict[int, None] = OrderedDict()
        # per instance, its latest publish as it reached this one: (frame stamp, arrivals then)
        self._last_ack: dict[str, tuple[int, int]] = {}
        self._arrivals = 0
        self._pending: list[Held] = []  # takeovers found outside a poll, returned by the next one

    # --- the table --------------------------------------------------------------------------------
    @property
    def mine(self) -> Member:
        return self.members[self.me]

    def owner(self, fid: int, stamp_ns: int, exclude: frozenset[str] = frozenset()) -> str | None:
        """The instance that owns frame ``fid`` stamped ``stamp_ns`` under the current table (the
        best of the others where the owner is in ``exclude``)."""
        names = [n for n, m in self.members.items() if m.covers(stamp_ns) and n not in exclude]
        if not names:
            return None
        if len(names) == 1:
            return names[0]
        hashes = {n: _weight(fid, n) for n in names}
        shares = {self.members[n].share for n in names}
        if len(shares) == 1 or None in shares:  # as the hash alone: what older code does, too
            return max(names, key=lambda n: (hashes[n], n))
        return max(names, key=lambda n: (_score(hashes[n], self.members[n].share), hashes[n], n))

    def announce(self) -> dict[str, int | float | None]:
        """This instance's own part of the table, as the status queryable publishes it."""
        return {"join_ns": self.mine.join_ns, "leave_ns": self.mine.leave_ns, "share": self.mine.share}

    def update_peers(self, alive: set[str], infos: dict[str, dict[str, Any]]) -> list[Held]:
        """Merge a poll of the peers: ``alive`` from liveliness, ``infos`` from their status queryables.

        Returns the held frames this instance must now take over, oldest first. A peer whose token is
        gone without a leave stamp (a crash), or that publishes nothing while its token stays (a
        stall), is closed at its last acknowledged frame; a name whose token comes back is a member
        again with the stamps it announces (a restart's new join stamp, or the old one of an
        instance whose link dropped: ``rejoined_peers``). A peer missing from ``infos`` (its status
        did not answer this time) keeps what was known of it.
        """
        changed = False
        for name in set(alive) | set(self.members):
            if name == self.me:
                continue
            m = self.members.get(name)
            info = infos.get(name)
            if name in alive:
                try:
                    join, leave = (_stamp(name, info, "join_ns"), _stamp(name, info, "leave_ns")) if info else (None, None)
                    share = _share(name, info) if info else (m.share if m is not None else None)
                except ShardInfoError:
                    self.counts["bad_peer_info"] += 1
                    continue
                if m is None:
                    self.members[name] = Member(join, leave, share)
                    changed = changed or join is not None
                elif not m.alive:
                    # Back after a gap: a restart announces a join stamp after its close; the same
                    # instance whose link dropped for a while (a router restart) its old one. Either
                    # way it is a member again as it announces itself, as every peer that saw it
                    # come back takes it: kept closed, it and its peers each detected every frame
                    # for good, having closed one another.
                    if join is not None:
                        if m.leave_ns is None or join <= m.leave_ns:
                            self.counts["rejoined_peers"] += 1
                        self.members[name] = Member(join, leave, share)
                        changed = True
                elif m.stalled:
                    if info is not None:
                        m.announced = (join, leave)  # taken up when it publishes again (on_ack)
                        m.share = share
                elif info is not None and (m.join_ns, m.leave_ns, m.share) != (join, leave, share):
                    m.join_ns, m.leave_ns, m.share = join, leave, share
                    changed = True
            elif m is not None and m.alive:
                m.alive = False
                changed = True
                if not m.stalled:
                    self._close(name, m, crashed=True)
        for name in self._stalled():
            m = self.members[name]
            m.stalled, m.announced = True, (m.join_ns, m.leave_ns)
            self.counts["stalled_peers"] += 1
            self._close(name, m, crashed=False)
            changed = True
        self._forget()
        take, self._pending = self._pending + (self._reassign() if changed else []), []
        return sorted(take, key=lambda h: h.stamp_ns)

    def _close(self, name: str, m: Member, crashed: bool) -> None:
        """Nothing after the frame ``name`` published last is its own any more.

        "Last" as its detections arrived, not the highest stamp: after one frame stamped far ahead
        the highest would keep the next half minute its own. Closing early loses nothing: what it
        did publish is acknowledged and skipped, what it did not is taken over.
        """
        if crashed and m.leave_ns is None:
            self.counts["crashed_peers"] += 1
        last = self._last_ack.get(name)
        if last is None:  # it never detected a frame (leaving or not): closed before its own join stamp
            m.join_ns, m.leave_ns = None, -1
        elif m.leave_ns is None or last[0] < m.leave_ns:
            # gone before its leave stamp too (a leave stamp set far ahead by a frame stamped
            # ahead, a leave cut short, a stall during its leave)
            m.leave_ns = last[0]

    def _stalled(self) -> list[str]:
        """Peers with a token that have published nothing for ``stall_frames`` arrivals since a frame
        of theirs came that they had not published when it came.

        A busy peer (newest frame only, T frame periods per inference) publishes something every T
        arrivals, whichever frames it skips, so it is taken for hung only when T >= stall_frames.
        """
        out = set()
        for h in self._held.values():
            if h.owner is None or h.owner == self.me or h.owner in out:
                continue
            m = self.members.get(h.owner)
            if m is None or not m.alive or m.stalled:
                continue
            since = self._last_ack.get(h.owner, (0, -1))[1]
            if h.arrival > since and self._arrivals - h.arrival >= self.stall_frames:
                out.add(h.owner)
        return sorted(out)

    def _forget(self) -> None:
        if self.newest_ns is None:
            return
        for name in [n for n, m in self.members.items()
                     if n != self.me and not m.alive and m.leave_ns is not None
                     and self.newest_ns - m.leave_ns > self.forget_ns]:
            del self.members[name]
            self._last_ack.pop(name, None)
            self.counts["forgotten_peers"] += 1

    # --- frames -----------------------------------------------------------------------------------
    def on_frame(self, fid: int, stamp_ns: int, payload: Any = None) -> Decision:
        """Decide about an arriving frame; frames of others are held for a possible takeover."""
        self.newest_ns = stamp_ns if self.newest_ns is None else max(self.newest_ns, stamp_ns)
        self._arrivals += 1
        me = self.mine
        pick = stamp_ns + (0 if self.alone else self.join_grace_ns)
        if me.join_ns is None and me.leave_ns is None:
            me.join_ns = pick
        elif me.leave_ns is None and me.join_ns is not None and pick < me.join_ns:
            # A frame stamped before the join stamp came: the first frame was stamped ahead (up to
            # a minute is accepted), and would have kept this instance watching that long. Brought
            # forward, still a grace ahead of this frame, as a first pick is: the peers learn it
            # before any frame it covers. (Once joined, only a frame more than a grace late
            # brings it forward, over frames long past.)
            me.join_ns = pick
        if fid in self._acked:
            return Decision(False, None, "done")
        owner = self.owner(fid, stamp_ns)
        if owner == self.me:
            self._mark_started(fid)
            self.counts["mine"] += 1
            return Decision(True, owner, "mine")
        self._hold(Held(fid, stamp_ns, payload, owner, self._arrivals))
        if me.join_ns is not None and stamp_ns < me.join_ns:
            self.counts["joining"] += 1
            return Decision(False, owner, "joining")
        self.counts["other"] += 1
        return Decision(False, owner, "leaving" if me.leave_ns is not None and stamp_ns > me.leave_ns else "other")

    def on_ack(self, fid: int, stamp_ns: int, instance: str) -> bool:
        """Detections for ``fid`` were published by ``instance`` (seen on the detections key).
        Returns whether that made a stalled peer a member again."""
        self._acked[fid] = None
        while len(self._acked) > 4 * self.ring:
            self._acked.popitem(last=False)
        self._held.pop(fid, None)
        m = self.members.get(instance)
        resumed = m is not None and m.stalled and m.alive
        if resumed:
            # a stalled peer publishes again: a member as it announces itself (its frames since
            # the stall were taken over, and it detects them too: twice, never lost)
            m.stalled = False
            m.join_ns, m.leave_ns = m.announced
            self.counts["resumed_peers"] += 1
            self._pending.extend(self._reassign())  # it only gains frames: normally nothing to take
        self._last_ack[instance] = (stamp_ns, self._arrivals)
        if len(self._last_ack) > _MAX_ACKERS:
            # names no poll has seen (anything may publish on the detections key, under any
            # instance name) must not grow this without bound; the members' entries stay
            for name in [n for n in self._last_ack if n not in self.members and n != instance]:
                del self._last_ack[name]
        return resumed

    def begin_leave(self) -> int:
        """Start a graceful leave; returns the stamp after which this instance detects nothing."""
        base = self.newest_ns if self.newest_ns is not None else 0
        me = self.mine
        if me.leave_ns is None:
            me.leave_ns = base + self.leave_grace_ns
            if me.join_ns is None or me.join_ns > me.leave_ns:
                me.join_ns = me.leave_ns + 1  # never joined: covers nothing
        return me.leave_ns

    def done_leaving(self) -> bool:
        """True once a frame past this instance's leave stamp has been seen."""
        me = self.mine
        return me.leave_ns is not None and self.newest_ns is not None and self.newest_ns > me.leave_ns

    def held(self) -> int:
        return len(self._held)

    # --- internals ----------------------------------------------------------------------------------
    def _hold(self, h: Held) -> None:
        self._held[h.fid] = h
        while len(self._held) > self.ring:
            _, old = self._held.popitem(last=False)
            if old.owner is not None:  # nobody covered it (a cold start): nobody was to detect it
                self.counts["held_expired"] += 1

    def _mark_started(self, fid: int) -> None:
        self._started[fid] = None
        while len(self._started) > 4 * self.ring:
            self._started.popitem(last=False)

    def _reassign(self) -> list[Held]:
        # A held frame is one nobody has published: where the table gives it to a peer that is gone
        # or hung (one closed at a later frame it published, before it got to this one: a frame it
        # had taken over, an older one of its own), it goes to the next in line. The same for every
        # instance that holds the same table; at worst a frame is detected twice, never lost.
        gone = frozenset(n for n, m in self.members.items() if n != self.me and (not m.alive or m.stalled))
        take = []
        for fid, h in list(self._held.items()):
            new = self.owner(fid, h.stamp_ns)
            if new in gone:
                new = self.owner(fid, h.stamp_ns, exclude=gone)
            if new == self.me and h.owner != self.me and fid not in self._acked and fid not in self._started:
                take.append(h)
                del self._held[fid]
                self._mark_started(fid)
            else:
                h.owner = new
        take.sort(key=lambda h: h.stamp_ns)
        self.counts["takeover"] += len(take)
        return take


MAX_SHARE = 1000.0


def _is_share(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v <= MAX_SHARE


def _share(peer: str, info: dict[str, Any]) -> float | None:
    if "share" not in info:  # older code: it ranks by the hash alone, and so must everyone with it
        return None
    v = info["share"]
    if _is_share(v):
        return float(v)
    raise ShardInfoError(peer, f"share is {v!r}, not a number above 0 and up to {MAX_SHARE:g}")


def _score(h: int, share: float) -> float:
    """Weighted rendezvous score of a 64-bit hash: ``share / -ln(u)``, u uniform in (0, 1) from its
    top 52 bits (exact in a float: u < 1 always; with 53, the top value rounded to 1.0)."""
    u = ((h >> 12) + 0.5) / (1 << 52)
    return share / -math.log(u)


def _stamp(peer: str, info: dict[str, Any], name: str) -> int | None:
    v = info.get(name)
    if v is None or (isinstance(v, int) and not isinstance(v, bool)):
        return v
    raise ShardInfoError(peer, f"{name} is {v!r}, not an integer stamp or null")


_MASK = (1 << 64) - 1
_MAX_ACKERS = 256  # instance names whose newest acknowledged frame is remembered, beyond the members


def _weight(fid: int, name: str) -> int:
    """Rendezvous weight of instance ``name`` for frame ``fid``: splitmix64 of the pair.

    The same in every process (Python's ``hash`` of a str is not), and well mixed, so each of n
    instances wins about 1/n of any run of frame ids.
    """
    z = (fid * 0x9E3779B97F4A7C15 + zlib.crc32(name.encode())) & _MASK
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
    return z ^ (z >> 31)

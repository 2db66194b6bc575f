"""The farm's SQLite store on its own: what goes in comes out, bad keys are named, files persist."""

import numpy as np
import pytest

from services.farm.store import ObjectStore, StoreError, parse_objects_key
from shared import keys
from shared.bus import Raw
from shared.codec import encode, encoding_of
from shared.schemas import Header, Object3D, Objects


def random_objects(rng, seq: int, n: int, stamp_ns: int) -> Objects:
    objs = []
    for i in range(n):
        located = bool(rng.random() < 0.8)
        pos = tuple(float(v) for v in rng.normal(0, 2, 3)) if located else None
        objs.append(Object3D(detection=i, class_id=int(rng.integers(0, 2)), class_name=["cabbage", "weed"][i % 2],
                             score=float(rng.random()), box=tuple(float(v) for v in rng.uniform(0, 1600, 4)),
                             status="ok" if located else "no-range", position_lidar=pos,
                             position_cam=pos, range_m=float(np.linalg.norm(pos)) if pos else None,
                             sigma_m=float(rng.uniform(0.001, 0.02)) if located else None,
                             n_points=int(rng.integers(5, 200)) if located else int(rng.integers(0, 5))))
    return Objects(header=Header(stamp_ns=stamp_ns, frame_id="camera", seq=seq, sync_id=seq),
                   detections_stamp_ns=stamp_ns, n_detections=n, objects=objs,
                   unlocated=sum(o.status != "ok" for o in objs))


def test_every_object_is_stored_with_its_fields():
    rng = np.random.default_rng(7)
    msgs = [random_objects(rng, seq, int(rng.integers(0, 12)), 1_000_000_000 + seq * 100_000_000) for seq in range(50)]
    with ObjectStore() as st:
        written = sum(st.add(keys.objects("r2", "cam1"), m, recv_ns=5) for m in msgs)
        rows = st.objects()
        assert st.counts() == (50, written) and len(rows) == written
        want = [(m.header.seq, o) for m in msgs for o in m.objects]
        for row, (seq, o) in zip(rows, want):
            assert (row["robot"], row["cam"], row["sync_id"], row["detection"]) == ("r2", "cam1", seq, o.detection)
            assert row["class_name"] == o.class_name and row["score"] == o.score and row["status"] == o.status
            assert (row["x"], row["y"], row["z"]) == (o.position_lidar or (None, None, None))
            assert row["sigma_m"] == o.sigma_m and row["n_points"] == o.n_points
            assert (row["u0"], row["v0"], row["u1"], row["v1"]) == o.box
        [s] = st.summary()
        assert (s.robot, s.cam, s.frames, s.objects) == ("r2", "cam1", 50, written)
        assert s.located == sum(o.status == "ok" for _, o in want)
        assert s.rate_hz == pytest.approx(10.0)
        sig = [o.sigma_m for _, o in want if o.sigma_m is not None]
        assert s.mean_sigma_mm == pytest.approx(1000 * np.mean(sig))


def test_empty_frames_count_and_robots_are_kept_apart():
    with ObjectStore() as st:
        empty = Objects(header=Header(stamp_ns=1, frame_id="camera"), detections_stamp_ns=1, n_detections=0,
                        objects=[])
        assert st.add(keys.objects("a", "cam0"), empty) == 0
        st.add(keys.objects("b", "cam0"), random_objects(np.random.default_rng(1), 0, 3, 2))
        summ = {s.robot: s for s in st.summary()}
        assert summ["a"].frames == 1 and summ["a"].objects == 0 and summ["b"].objects == 3
        assert len(st.objects(robot="b")) == 3 and st.objects(robot="a") == []


@pytest.mark.parametrize("key", ["cabbage/r1/detector/cam0/detections", "cabbage/r1/fusion/cam0",
                                 "elsewhere/r1/fusion/cam0/objects", "cabbage/r 1/fusion/cam0/objects"])
def test_a_key_that_is_not_an_objects_key_is_refused_by_name(key):
    with ObjectStore() as st:
        with pytest.raises(StoreError) as err:
            st.add(key, random_objects(np.random.default_rng(0), 0, 2, 1))
        assert err.value.key == key
        assert st.counts() == (0, 0)  # nothing half-written


def test_parse_objects_key_round_trips_the_key_table():
    assert parse_objects_key(keys.objects("robot-7", "cam.left")) == ("robot-7", "cam.left")


def test_the_file_persists_and_appends(tmp_path):
    db = tmp_path / "farm.sqlite"
    rng = np.random.default_rng(3)
    with ObjectStore(db) as st:
        n1 = st.add(keys.objects("r1", "cam0"), random_objects(rng, 0, 4, 10))
    with ObjectStore(db) as st:
        n2 = st.add(keys.objects("r1", "cam0"), random_objects(rng, 1, 5, 20))
        assert st.counts() == (2, n1 + n2)


def _approx(summaries):
    return [(s.robot, s.cam, s.frames, s.objects, s.located, s.first_ns, s.last_ns, pytest.approx(s.mean_score),
             None if s.mean_sigma_mm is None else pytest.approx(s.mean_sigma_mm)) for s in summaries]


def test_running_totals_agree_with_the_file_and_survive_a_reopen(tmp_path):
    """The live summary is kept in memory; it must say what a full scan of the file says."""
    db = tmp_path / "farm.sqlite"
    rng = np.random.default_rng(11)
    with ObjectStore(db) as st:
        for seq in rng.permutation(40):  # out-of-order stamps: first/last must still be min/max
            robot, cam = ["r1", "r2"][seq % 2], ["cam0", "cam1"][seq % 3 % 2]
            st.add(keys.objects(robot, cam), random_objects(rng, int(seq), int(rng.integers(0, 8)), 10**9 + int(seq)))
        live, classes = st.summary(), st.class_counts()
        assert _approx(live) == _approx(st.summary_from_db()) and len(live) == 4
    with ObjectStore(db) as st:
        assert _approx(st.summary()) == _approx(live) and st.class_counts() == classes
        st.add(keys.objects("r1", "cam0"), random_objects(rng, 99, 3, 5))
        assert _approx(st.summary()) == _approx(st.summary_from_db())


def test_farm_worker_counts_bad_payloads_and_keeps_what_it_stored():
    from services.farm.service import Farm

    with ObjectStore() as st:
        farm = Farm(st)  # handle() needs neither a session nor the worker
        good = random_objects(np.random.default_rng(5), 0, 3, 1)
        k = keys.objects("r1", "cam0")
        farm.handle(Raw(k, encode(good), encoding_of(good), 2))
        farm.handle(Raw(k, b"\x93not-msgpack-objects", encoding_of(good), 3))
        farm.handle(Raw("cabbage/r1/fusion/cam0/other", encode(good), encoding_of(good), 4))
        c = farm.stats.counters()
        assert (c["frames"], c["objects"], c["malformed"], c["bad_key"]) == (1, 3, 1, 1)
        assert st.counts() == (1, 3)


def test_a_database_error_is_counted_and_the_worker_goes_on(tmp_path):
    import sqlite3

    from services.farm.service import Farm

    st = ObjectStore(tmp_path / "farm.sqlite")
    farm = Farm(st)
    msg = random_objects(np.random.default_rng(2), 0, 2, 1)
    k = keys.objects("r1", "cam0")
    farm.handle(Raw(k, encode(msg), encoding_of(msg), 1))
    st._db.close()  # what a vanished or broken file looks like to the writer
    farm.handle(Raw(k, encode(msg), encoding_of(msg), 2))
    assert farm.stats.get("db_errors") == 1 and farm.stats.get("frames") == 1
    with pytest.raises(sqlite3.ProgrammingError):
        st._db.execute("SELECT 1")
    with ObjectStore(tmp_path / "farm.sqlite") as again:
        assert again.counts() == (1, 2)  # what was filed before the error is still there


def test_an_unknown_synchronous_mode_is_refused_before_the_file_is_touched(tmp_path):
    with pytest.raises(StoreError, match="synchronous='SOMETIMES'"):
        ObjectStore(tmp_path / "farm.sqlite", synchronous="SOMETIMES")
    assert not (tmp_path / "farm.sqlite").exists()


def test_the_summary_table_is_whole_at_80_columns():
    """An ssh session or a pipe gives the live table 80 columns: every header and figure stays whole."""
    import io

    from rich.console import Console

    from services.farm.service import Farm, summary_table

    rng = np.random.default_rng(8)
    with ObjectStore() as st:
        for robot in ("robot1", "robot12"):
            for seq in range(25):  # 10 Hz for 2.4 s
                st.add(keys.objects(robot, "cam0"), random_objects(rng, seq, 17, 1_797_000_000_000_000_000 + seq * 100_000_000))
        con = Console(width=80, record=True, file=io.StringIO())
        con.print(summary_table(st, Farm(st).stats))
        text = con.export_text()
    lines = [ln.split() for ln in text.splitlines()]
    assert ["robot/cam", "frames", "objects", "located", "Hz", "score", "σ", "mm", "last", "UTC"] in lines, text
    rows = [w for w in lines if w[:1] in (["robot1/cam0"], ["robot12/cam0"])]
    assert [w[:3] for w in rows] == [["robot1/cam0", "25", "425"], ["robot12/cam0", "25", "425"]], text
    assert all(w[4] == "10.0" for w in rows) and "…" not in text, text


def test_a_number_sqlite_cannot_hold_is_counted_and_the_worker_files_what_follows():
    # msgpack carries uint64: a seq of 2**64 - 1 decoded, and SQLite's OverflowError killed the
    # worker for good (the farm kept receiving and filed nothing more). The schema refuses such a
    # seq at decoding now (malformed); a count the schema leaves open is the store's to refuse.
    from services.farm.service import Farm

    rng = np.random.default_rng(9)
    with ObjectStore() as st:
        farm = Farm(st)
        k = keys.objects("r1", "cam0")
        bad = random_objects(rng, 0, 2, 2)
        bad.header.seq = 2**64 - 1
        farm.handle(Raw(k, encode(bad), encoding_of(bad), 2))
        huge_points = random_objects(rng, 3, 1, 3)
        huge_points.objects[0].n_points = 2**63
        farm.handle(Raw(k, encode(huge_points), encoding_of(huge_points), 3))
        good = random_objects(rng, 4, 3, 4)
        farm.handle(Raw(k, encode(good), encoding_of(good), 4))
        assert farm.stats.get("malformed") == 1 and farm.stats.get("bad_value") == 1
        assert farm.stats.get("frames") == 1
        assert "does not fit SQLite's 64-bit integers" in farm.stats.reasons()["bad_value"]
        assert st.counts() == (1, 3)


def test_a_crash_in_the_store_is_counted_not_the_workers_end(monkeypatch):
    from services.farm.service import Farm

    with ObjectStore() as st:
        farm = Farm(st)
        msg = random_objects(np.random.default_rng(3), 0, 2, 1)
        k = keys.objects("r1", "cam0")
        real_add = st.add
        monkeypatch.setattr(st, "add", lambda *a: (_ for _ in ()).throw(RuntimeError("boom")))
        farm.handle(Raw(k, encode(msg), encoding_of(msg), 1))
        monkeypatch.setattr(st, "add", real_add)
        farm.handle(Raw(k, encode(msg), encoding_of(msg), 2))
        assert farm.stats.get("store_errors") == 1 and farm.stats.get("frames") == 1


def test_a_locked_file_is_waited_for_and_the_message_is_filed(tmp_path):
    import sqlite3
    import threading

    from services.farm.service import Farm

    db = tmp_path / "farm.sqlite"
    st = ObjectStore(db)
    st._db.execute("PRAGMA busy_timeout = 100")  # the store's own wait, short for the test
    farm = Farm(st, busy_retry_s=30)
    other = sqlite3.connect(db, isolation_level=None, check_same_thread=False)
    other.execute("BEGIN IMMEDIATE")  # a backup or the sqlite3 shell holding the write lock
    threading.Timer(1.0, other.rollback).start()
    msg = random_objects(np.random.default_rng(4), 0, 4, 1)
    farm.handle(Raw(keys.objects("r1", "cam0"), encode(msg), encoding_of(msg), 1))
    assert st.counts() == (1, 4) and farm.stats.get("db_errors") == 0
    assert farm.stats.get("db_retries") >= 1
    other.close()
    st.close()


def test_nan_in_a_message_leaves_the_live_summary_as_the_file_has_it():
    rng = np.random.default_rng(11)
    with ObjectStore() as st:
        a = random_objects(rng, 0, 4, 1)
        a.objects[0].sigma_m = float("nan")
        a.objects[0].status = "ok"
        a.objects[1].sigma_m = 0.004
        st.add(keys.objects("r1", "cam0"), a)
        live, db = st.summary()[0], st.summary_from_db()[0]
        assert np.isfinite(live.mean_sigma_mm)
        assert live.mean_sigma_mm == pytest.approx(db.mean_sigma_mm)


def test_a_score_that_is_not_a_number_is_refused_by_the_schema():
    # the store's score column is NOT NULL and SQLite files NaN as NULL: the message would be lost
    # at the database; the schema names it at decoding instead
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="finite number"):
        Object3D(detection=0, class_id=0, class_name="cabbage", score=float("nan"), box=(0, 0, 1, 1))


def _make_read_only(path):
    """The file, unwritable for this process; None where that cannot be done here (root without chattr)."""
    import os
    import shutil
    import subprocess

    if os.geteuid() != 0:
        path.chmod(0o444)
        return lambda: path.chmod(0o644)
    made = shutil.which("chattr") and subprocess.run(["chattr", "+i", str(path)], check=False, capture_output=True)
    if made and made.returncode == 0:
        return lambda: subprocess.run(["chattr", "-i", str(path)], check=True)
    return None


def test_a_file_this_user_may_not_write_is_refused_at_open(tmp_path):
    import sqlite3

    db = tmp_path / "farm.sqlite"
    with ObjectStore(db) as st:
        st.add(keys.objects("r1", "cam0"), random_objects(np.random.default_rng(5), 0, 2, 1))
    for extra in ("-wal", "-shm"):
        (tmp_path / f"farm.sqlite{extra}").unlink(missing_ok=True)
    undo = _make_read_only(db)
    if undo is None:
        pytest.skip("cannot make a file read-only for root here (no chattr +i on this filesystem)")
    try:
        with pytest.raises(sqlite3.OperationalError, match="readonly|read-only|unable to open"):
            ObjectStore(db)
    finally:
        undo()


def test_a_file_of_another_program_or_version_is_refused_before_anything_is_added(tmp_path):
    import sqlite3

    other = tmp_path / "other.sqlite"
    with sqlite3.connect(other) as con:
        con.execute("CREATE TABLE readings (t REAL)")
    with pytest.raises(StoreError, match="not a farm database .it holds tables readings"):
        ObjectStore(other)
    newer = tmp_path / "newer.sqlite"
    with sqlite3.connect(newer) as con:
        con.execute("CREATE TABLE meta (name TEXT PRIMARY KEY, value TEXT NOT NULL)")
        con.execute("INSERT INTO meta VALUES ('schema_version', '2')")
        con.execute("CREATE TABLE objects (id INTEGER PRIMARY KEY, when_ns INTEGER)")
    with pytest.raises(StoreError, match="database schema v2, this farm writes v1"):
        ObjectStore(newer)
    for path, want in ((other, {"readings"}), (newer, {"meta", "objects"})):
        with sqlite3.connect(path) as con:
            assert {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")} == want


def test_an_infinite_sigma_is_null_in_the_file_and_the_summary_agrees_after_a_reopen(tmp_path):
    db = tmp_path / "farm.sqlite"
    rng = np.random.default_rng(12)
    msg = random_objects(rng, 0, 3, 1)
    for o, sigma in zip(msg.objects, (0.004, float("inf"), float("nan"))):
        o.status, o.sigma_m = "ok", sigma
    o = msg.objects[1]
    o.position_lidar = (float("inf"), 1.0, 2.0)
    with ObjectStore(db) as st:
        st.add(keys.objects("r1", "cam0"), msg)
        rows = st.objects()
        assert [r["sigma_m"] for r in rows] == [0.004, None, None] and rows[1]["x"] is None
        live = st.summary()[0].mean_sigma_mm
        assert live == pytest.approx(4.0) and st.summary_from_db()[0].mean_sigma_mm == pytest.approx(4.0)
    with ObjectStore(db) as st:
        assert st.summary()[0].mean_sigma_mm == pytest.approx(4.0)


def test_the_rate_is_the_recent_frames_whatever_came_before(tmp_path):
    """Two 10 Hz runs a day apart, and a stamp from before the robot's clock was set: 10 Hz."""
    db = tmp_path / "farm.sqlite"
    rng = np.random.default_rng(13)
    k = keys.objects("r1", "cam0")
    with ObjectStore(db) as st:
        st.add(k, random_objects(rng, 0, 1, 5))  # a robot clock not yet set: 1970
        day = 86_400 * 10**9
        for run in (1, 2):
            for i in range(60):
                st.add(k, random_objects(rng, i, 1, run * day + i * 100_000_000))
        assert st.summary()[0].rate_hz == pytest.approx(10.0)
        assert st.summary_from_db()[0].rate_hz == pytest.approx(10.0)
    with ObjectStore(db) as st:
        assert st.summary()[0].rate_hz == pytest.approx(10.0)


@pytest.mark.parametrize("locked_s, filed", [(1.0, 4), (30.0, 0)])
def test_at_stop_what_was_received_is_filed_or_counted_while_the_file_is_locked(tmp_path, locked_s, filed):
    import sqlite3
    import threading
    import time

    from services.farm.service import Farm

    db = tmp_path / "farm.sqlite"
    st = ObjectStore(db)
    farm = Farm(st, busy_retry_s=60, drain_s=2.0)
    farm._worker.start()
    other = sqlite3.connect(db, isolation_level=None, check_same_thread=False)
    other.execute("BEGIN IMMEDIATE")  # a backup holding the write lock
    release = threading.Timer(locked_s, other.rollback)
    release.start()
    rng = np.random.default_rng(4)
    for seq in range(4):
        msg = random_objects(rng, seq, 2, seq + 1)
        farm.queue.put(Raw(keys.objects("r1", "cam0"), encode(msg), encoding_of(msg), seq))
    time.sleep(0.3)
    t0 = time.monotonic()
    farm.close()
    assert time.monotonic() - t0 < 2.0 + 5.0 and not farm._worker.is_alive()
    release.cancel()
    other.close()
    assert st.counts()[0] == filed
    lost = farm.stats.get("dropped_at_stop") + farm.stats.get("db_errors")
    assert filed + lost == 4, farm.stats.counters()
    st.close()

"""The farm and offline robots: it files from the robots it reaches, retries the others in the
background, and gives up only when it reaches none at start."""

import itertools
import os
import signal
import sqlite3
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
import zenoh

from services.farm.service import Farm, FarmOptions, RobotLinks, zenoh_configs
from services.farm.store import ObjectStore
from shared import keys
from shared.schemas import Objects
from shared.service import wait_for
from shared.testing import REPO, free_port
from tests.router.helpers import RouterProc, make_certs, robot_client
from tests.router.test_security import objects_msg


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    return make_certs(tmp_path_factory.mktemp("certs"))


def _identity(certs) -> list[str]:
    return ["--ca", str(certs / "ca.pem"), "--cert", str(certs / "farm.pem"), "--key", str(certs / "farm.key")]


def _rows(db) -> list[tuple]:
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as con:
            return con.execute("SELECT robot, sync_id FROM objects ORDER BY id").fetchall()
    except sqlite3.OperationalError:  # not created yet
        return []


class _Session:
    """Stands in for a Zenoh session in the retry-logic test: subscriptions only."""

    closed = False

    def declare_subscriber(self, selector, cb):
        return type("Sub", (), {"undeclare": lambda self: None})()

    def close(self):
        self.closed = True


def test_robot_links_retry_the_unreachable_with_back_off(tmp_path, certs):
    confs = zenoh_configs(FarmOptions(connect=["tls/up:7448", "tls/later:7448"], ca=str(certs / "ca.pem"),
                                      cert=str(certs / "farm.pem"), key=str(certs / "farm.key")))
    tries: dict[str, int] = {"tls/up:7448": 0, "tls/later:7448": 0}
    answered = threading.Event()

    def open_session(conf):
        import json

        (ep,) = json.loads(conf.get_json("connect/endpoints"))
        tries[ep] += 1
        if ep == "tls/later:7448" and tries[ep] < 3:
            raise zenoh.ZError("Unable to connect")
        if ep == "tls/later:7448":
            answered.set()
        return _Session()

    with ObjectStore(str(tmp_path / "f.sqlite")) as store:
        farm = Farm(store)
        links = RobotLinks(confs, farm, retry_s=0.05, retry_max_s=0.1, open_session=open_session)
        assert links.start() == ["tls/up:7448"]
        assert links.unreachable == ["tls/later:7448"] and "Unable to connect" in links.errors["tls/later:7448"]
        assert answered.wait(5)
        assert wait_for(lambda: not links.unreachable, 2)
        assert tries == {"tls/up:7448": 1, "tls/later:7448": 3} and not links.errors
        assert len(farm._subs) == 2  # the late robot was subscribed to as well
        sessions = list(links.sessions.values())
        farm.close()
        links.close()
    assert all(s.closed for s in sessions)


@contextmanager
def _farm(log, *args: str) -> Iterator[subprocess.Popen]:
    """`cabbage farm ARGS` in its own process, its output to ``log``; killed at the end if it is
    still running (a test that passes has stopped it with `_stop_cleanly`)."""
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "shared.cli", "farm", *args], cwd=REPO,
                                env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=out, stderr=subprocess.STDOUT)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _stop_cleanly(farm: subprocess.Popen, log) -> None:
    farm.send_signal(signal.SIGTERM)
    assert farm.wait(10) == 0, log.read_text()


def _files_from(router, robot: str, seq: int, db, log) -> None:
    """A robot client of ``router`` publishes objects until the farm has filed a row of ``robot``."""
    with robot_client(router) as bus:
        pub = bus.publisher(keys.objects(robot, "cam0"), Objects, qos="block")
        assert wait_for(lambda: pub.put(objects_msg(seq)) and any(r[0] == robot for r in _rows(db)), 20, 0.1), \
            log.read_text()


def test_farm_keeps_filing_from_the_robot_that_is_up_and_picks_up_the_one_that_comes_back(tmp_path, certs):
    up = RouterProc(tmp_path, certs, robot="r1")
    later = RouterProc(tmp_path, certs, robot="r2")
    try:
        assert up.wait_listening() and later.wait_listening(), up.text() + later.text()
        later.stop()  # robot 2 is offline when the farm starts
        db = tmp_path / "farm.sqlite"
        log = tmp_path / "farm.log"
        with _farm(log, "--connect", f"tls/127.0.0.1:{up.tls_port}", "--connect", f"tls/127.0.0.1:{later.tls_port}",
                   *_identity(certs), "--db", str(db), "--no-live", "--refresh", "0.2", "--retry-max", "1") as farm:
            _files_from(up, "r1", 1, db, log)
            assert farm.poll() is None, log.read_text()
            assert f"cannot reach tls/127.0.0.1:{later.tls_port}" in log.read_text()
            later.proc = later._spawn()  # robot 2 comes online on the same ports
            assert later.wait_listening(), later.text()
            _files_from(later, "r2", 2, db, log)
            assert f"reached tls/127.0.0.1:{later.tls_port}" in log.read_text()
            _stop_cleanly(farm, log)
    finally:
        up.stop()
        later.stop()


def test_farm_exits_3_when_no_robot_answers_at_start(tmp_path, certs):
    dead = [f"tls/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"]
    out = subprocess.run([sys.executable, "-m", "shared.cli", "farm", "--connect", dead[0], "--connect", dead[1],
                          *_identity(certs), "--db", str(tmp_path / "x.sqlite"), "--duration", "5", "--no-live"],
                         cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
                         timeout=60, check=False)
    assert out.returncode == 3, out.stdout + out.stderr
    assert f"cannot reach {dead}, no robot router answered" in out.stderr and "--wait keeps trying" in out.stderr


def test_with_wait_a_farm_started_before_its_robot_files_it_once_it_is_up(tmp_path, certs):
    robot = RouterProc(tmp_path, certs, robot="r3")
    try:
        assert robot.wait_listening(), robot.text()
        robot.stop()  # off when the farm starts
        db, log = tmp_path / "farm.sqlite", tmp_path / "farm.log"
        with _farm(log, "--connect", f"tls/127.0.0.1:{robot.tls_port}", *_identity(certs), "--db", str(db),
                   "--no-live", "--refresh", "0.2", "--retry-max", "1", "--wait") as farm:
            assert wait_for(lambda: "waiting for it (--wait)" in log.read_text(), 20), log.read_text()
            assert farm.poll() is None, log.read_text()
            robot.proc = robot._spawn()
            assert robot.wait_listening(), robot.text()
            _files_from(robot, "r3", 3, db, log)
            _stop_cleanly(farm, log)
    finally:
        robot.stop()


def test_a_certificate_and_key_given_the_other_way_round_are_named(tmp_path, certs):
    out = subprocess.run([sys.executable, "-m", "shared.cli", "farm", "--connect", "tls/127.0.0.1:9",
                          "--ca", str(certs / "ca.pem"), "--cert", str(certs / "farm.key"),
                          "--key", str(certs / "farm.pem"), "--db", str(tmp_path / "x.sqlite"), "--no-live"],
                         cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
                         timeout=60, check=False)
    assert out.returncode == 2, out.stdout + out.stderr
    assert f"farm: --cert {certs / 'farm.key'}: holds no certificate but PRIVATE KEY (were --cert and --key " \
           "swapped?)" in out.stderr, out.stderr


def test_an_encrypted_key_and_a_key_given_as_the_ca_are_named(tmp_path, certs):
    from services.farm.service import FarmConfigError

    enc = tmp_path / "enc.key"
    subprocess.run(["openssl", "pkey", "-in", str(certs / "farm.key"), "-aes256", "-passout", "pass:x",
                    "-out", str(enc)], check=True, capture_output=True)
    with pytest.raises(FarmConfigError, match="enc.key: is encrypted with a passphrase, which the farm cannot give"):
        zenoh_configs(FarmOptions(connect=["tls/r:7448"], ca=str(certs / "ca.pem"), cert=str(certs / "farm.pem"),
                                  key=str(enc)))
    with pytest.raises(FarmConfigError) as err:
        zenoh_configs(FarmOptions(connect=["tls/r:7448"], ca=str(certs / "farm.key"), cert=str(certs / "farm.pem"),
                                  key=str(certs / "farm.key")))
    assert str(err.value).endswith("farm.key: holds no certificate but PRIVATE KEY"), err.value  # no swap hint


def test_one_router_reached_by_two_names_is_filed_from_once(tmp_path, certs):
    """robot1.local and its address given both: one subscriber, not two (each message filed once)."""
    router = RouterProc(tmp_path, certs, robot="r5")
    try:
        assert router.wait_listening(), router.text()
        confs = zenoh_configs(FarmOptions(connect=[f"tls/127.0.0.1:{router.tls_port}",
                                                   f"tls/localhost:{router.tls_port}"],
                                          ca=str(certs / "ca.pem"), cert=str(certs / "farm.pem"),
                                          key=str(certs / "farm.key")))
        with ObjectStore(str(tmp_path / "f.sqlite")) as store:
            farm = Farm(store)
            links = RobotLinks(confs, farm)
            try:
                assert len(links.start()) == 2 and links.unreachable == []
                assert len(links.sessions) == 1 and len(farm._subs) == 1
                assert links.aliases == {f"tls/localhost:{router.tls_port}": f"tls/127.0.0.1:{router.tls_port}"}
                assert farm.stats.get("same_router") == 1
                with robot_client(router) as bus:
                    pub = bus.publisher(keys.objects("r5", "cam0"), Objects, qos="block")
                    seq = itertools.count()  # every message its own: one filed twice shows
                    assert wait_for(lambda: pub.put(objects_msg(next(seq))) and store.counts()[0] >= 1, 20, 0.2)
                    for _ in range(5):
                        pub.put(objects_msg(next(seq)))
                    assert wait_for(lambda: farm.stats.get("received") >= store.counts()[0] > 5, 10)
                    sent = farm.stats.get("received")
                    assert wait_for(lambda: store.counts()[0] == sent, 5)
                seqs = [r["sync_id"] for r in store.objects() if r["detection"] == 0]
                assert len(seqs) == len(set(seqs)), seqs  # no message twice
            finally:
                farm.close()
                links.close()
    finally:
        router.stop()

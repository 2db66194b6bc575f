"""The robot router over real processes: the farm's mTLS link, who is refused, what the farm may do."""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from shared import keys
from shared.codec import decode
from shared.schemas import Header, Image, Object3D, Objects, Status
from shared.service import wait_for
from shared.testing import REPO
from tests.router.helpers import make_certs, render, tls_client

ROBOT = "r1"


def objects_msg(seq: int) -> Objects:
    obj = Object3D(detection=0, class_id=0, class_name="cabbage", score=0.875, box=(10.0, 20.0, 110.0, 140.0),
                   position_lidar=(2.5, 0.125 * seq, -0.75), position_cam=(0.1, 0.2, 2.6), range_m=2.61,
                   sigma_m=0.004, n_points=37, head_size_m=0.21)
    miss = Object3D(detection=1, class_id=0, class_name="cabbage", score=0.5, box=(0.0, 0.0, 5.0, 5.0),
                    status="no-range")
    return Objects(header=Header(stamp_ns=time.time_ns(), frame_id="camera", seq=seq, sync_id=1000 + seq),
                   detections_stamp_ns=time.time_ns(), n_detections=2, objects=[obj, miss], unlocated=1)


def _rows(db) -> list[tuple]:
    if not db.exists():
        return []
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as con:
            return con.execute("SELECT robot, cam, sync_id, class_name, score, status, x, y, z, sigma_m, n_points"
                               " FROM objects ORDER BY id").fetchall()
    except sqlite3.OperationalError:  # the farm has not created its tables yet
        return []


def test_farm_over_tls_stores_what_a_robot_service_publishes(router, robot, certs, tmp_path):
    db = tmp_path / "farm.sqlite"
    farm = subprocess.Popen(
        [sys.executable, "-m", "shared.cli", "farm", "--connect", f"tls/127.0.0.1:{router.tls_port}",
         "--ca", str(certs / "ca.pem"), "--cert", str(certs / "farm.pem"), "--key", str(certs / "farm.key"),
         "--db", str(db), "--no-live", "--refresh", "0.2"],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        pub = robot.publisher(keys.objects(ROBOT, "cam0"), Objects, qos="block")
        seq = 0

        def published_and_stored() -> bool:
            nonlocal seq
            pub.put(objects_msg(seq))
            seq += 1
            return len(_rows(db)) >= 10

        assert wait_for(published_and_stored, 20, step=0.05), "the farm stored nothing: " + router.text()
    finally:
        farm.send_signal(signal.SIGTERM)
        out = farm.communicate(timeout=10)[0].decode(errors="replace")
    assert farm.returncode == 0, out
    rows = _rows(db)
    ok = [r for r in rows if r[5] == "ok"]
    miss = [r for r in rows if r[5] == "no-range"]
    assert len(ok) == len(miss) >= 5
    r = ok[-1]
    assert r[:2] == (ROBOT, "cam0") and r[3] == "cabbage" and r[4] == 0.875
    n = r[2] - 1000
    assert (r[6], r[7], r[8]) == (2.5, 0.125 * n, -0.75) and r[9] == 0.004 and r[10] == 37
    assert miss[-1][6:9] == (None, None, None)
    assert "cabbage farm" in out and ROBOT in out  # the summary table was printed at the end


def test_a_client_without_the_farm_certificate_is_refused(router, certs, tmp_path):
    with pytest.raises(Exception, match="Unable to connect"):
        tls_client(router, certs, None)  # trusts our CA but presents no certificate
    other = make_certs(tmp_path / "other-ca")  # a certificate from another CA, same common name
    with pytest.raises(Exception, match="Unable to connect"):
        tls_client(router, certs, other)
    assert router.proc.poll() is None, "the router died of a refused handshake"


def test_farm_cli_exits_with_a_clear_error_when_refused(router, tmp_path):
    other = make_certs(tmp_path / "other-ca")
    out = subprocess.run(
        [sys.executable, "-m", "shared.cli", "farm", "--connect", f"tls/127.0.0.1:{router.tls_port}",
         "--ca", str(other / "ca.pem"), "--cert", str(other / "farm.pem"), "--key", str(other / "farm.key"),
         "--db", str(tmp_path / "x.sqlite"), "--duration", "1", "--no-live"],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 3, out.stdout + out.stderr
    assert f"cannot reach ['tls/127.0.0.1:{router.tls_port}']" in out.stderr and "a TLS handshake the router refused" in \
        out.stderr, out.stderr


def test_the_farm_identity_cannot_publish_on_robot_keys(router, robot, certs):
    heard: list[tuple[str, bytes]] = []
    zsub = robot.session.declare_subscriber("cabbage/**", lambda s: heard.append((str(s.key_expr),
                                                                                  s.payload.to_bytes())))
    try:
        with tls_client(router, certs, certs) as farm:
            got: list[Objects] = []
            farm.subscribe(keys.all_objects(), Objects, got.append, mode="fifo")
            farm_pub = farm.publisher(keys.objects(ROBOT, "cam0"), Objects, qos="block")
            img_pub = farm.publisher(keys.image(ROBOT, "cam0"), Image, qos="block")
            farm.token(keys.alive(ROBOT, "detector", "evil"))
            farm.queryable(keys.status(ROBOT, "detector", "evil"),
                           lambda: Status(service="detector", instance="evil", robot=ROBOT, pid=0, uptime_s=0))
            # The link works: what the robot publishes on a result key reaches the farm ...
            robot_pub = robot.publisher(keys.objects(ROBOT, "cam0"), Objects, qos="block")
            assert wait_for(lambda: robot_pub.put(objects_msg(7)) and got, 10)
            # ... but nothing the farm sends reaches the robot: no put on any key,
            fake = objects_msg(666)
            for _ in range(20):
                farm_pub.put(fake)
                img_pub.put(Image(header=Header(stamp_ns=1, frame_id="camera"), encoding="mono8", width=1,
                                  height=1, data=b"\0"))
                time.sleep(0.02)
            time.sleep(0.5)
            # no liveliness token, no queryable.
            assert robot.alive(keys.alive(ROBOT, "detector", "evil"), 1.0) == []
            assert robot.get(keys.status(ROBOT, "detector", "evil"), Status, 1.0) == []
    finally:
        zsub.undeclare()
    assert heard, "the robot-side subscriber heard nothing at all: the test proves nothing"
    assert [k for k, _ in heard if k != keys.objects(ROBOT, "cam0")] == [], "farm images reached the robot"
    seqs = {decode(p, k, None, Objects).header.seq for k, p in heard}
    assert seqs == {7}, f"farm puts reached the robot (seqs {sorted(seqs)})"


def test_another_identity_signed_by_our_ca_gets_nothing(router, robot, certs, tmp_path):
    intruder = make_certs(tmp_path / "intruder", reuse_ca_from=certs, FARM_CN="someone-else")
    robot_pub = robot.publisher(keys.objects(ROBOT, "cam0"), Objects, qos="block")
    with tls_client(router, certs, intruder) as other:  # the TLS handshake passes: same CA
        got: list[Objects] = []
        other.subscribe(keys.all_objects(), Objects, got.append, mode="fifo")
        for i in range(20):
            robot_pub.put(objects_msg(i))
            time.sleep(0.05)
        assert other.alive(keys.all_alive(), 1.0) == []
        assert other.get(keys.all_status(), Status, 1.0) == []
    assert got == [], "access control let an unknown common name subscribe"


def test_cabbage_status_over_tls_with_the_farm_config(router, certs, tmp_path):
    conf = render("farm", tmp_path / "farm.json5", certs,
                  {'"tls/robot1.local:7448"': f'"tls/127.0.0.1:{router.tls_port}"'})
    env = {**os.environ, "PYTHONPATH": str(REPO), "CABBAGE_ZENOH_CONFIG": str(conf)}
    out = subprocess.run([sys.executable, "-m", "shared.cli", "status", "--robot", ROBOT, "--json",
                          "--timeout", "2"], cwd=REPO, env=env, capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 0, out.stdout + out.stderr
    rows = json.loads(out.stdout)
    router_row = [r for r in rows if r["service"] == "router"]
    assert router_row and router_row[0]["status"]["info"]["listen"][1] == f"tls/127.0.0.1:{router.tls_port}"


def test_healthcheck_answers_for_a_live_service_and_not_for_an_absent_one(router):
    env = {**os.environ, "PYTHONPATH": str(REPO), "CABBAGE_ROBOT": ROBOT,
           "CABBAGE_ZENOH_CONNECT": "tcp/router:7447",  # overridden below, as in the router's container
           "CABBAGE_ZENOH_LISTEN": f"tcp/127.0.0.1:{router.tcp_port}"}  # must not be listened on again
    ep = f"tcp/127.0.0.1:{router.tcp_port}"

    def health(*args):
        return subprocess.run([sys.executable, "-m", "shared.healthcheck", *args, "--connect", ep, "--timeout", "1"],
                              cwd=REPO, env=env, capture_output=True, text=True, timeout=60, check=False)

    up = health("router")
    assert up.returncode == 0 and up.stdout.startswith("healthy: cabbage/r1/router/0/status"), up.stdout + up.stderr
    down = health("detector")
    assert down.returncode == 1 and "cabbage/r1/detector/0/status: no status answer" in down.stdout


def test_one_farm_stores_two_robots_through_their_own_routers(router, robot, certs, tmp_path):
    from tests.router.helpers import RouterProc, robot_client

    second = RouterProc(tmp_path, certs, robot="r2")
    db = tmp_path / "fleet.sqlite"
    farm = None
    try:
        assert second.wait_listening(), second.text()
        farm = subprocess.Popen(
            [sys.executable, "-m", "shared.cli", "farm", "--connect", f"tls/127.0.0.1:{router.tls_port}",
             "--connect", f"tls/127.0.0.1:{second.tls_port}", "--ca", str(certs / "ca.pem"),
             "--cert", str(certs / "farm.pem"), "--key", str(certs / "farm.key"), "--db", str(db), "--no-live"],
            cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        with robot_client(second) as robot2:
            pubs = [robot.publisher(keys.objects(ROBOT, "cam0"), Objects, qos="block"),
                    robot2.publisher(keys.objects("r2", "cam0"), Objects, qos="block")]

            def both_stored() -> bool:
                for p in pubs:
                    p.put(objects_msg(1))
                return {r[0] for r in _rows(db)} == {ROBOT, "r2"}

            assert wait_for(both_stored, 20, step=0.05), second.text()
    finally:
        if farm is not None:
            farm.send_signal(signal.SIGTERM)
            out = farm.communicate(timeout=10)[0].decode(errors="replace")
            assert farm.returncode == 0, out
        second.stop()


def test_the_farm_resumes_after_the_robot_router_restarts(certs, tmp_path):
    """Clients reconnect by themselves after a gap (DESIGN: a few seconds); the farm keeps storing."""
    from tests.router.helpers import RouterProc, robot_client

    r = RouterProc(tmp_path, certs, robot="r3")
    db = tmp_path / "farm.sqlite"
    farm = None
    try:
        assert r.wait_listening(), r.text()
        farm = subprocess.Popen(
            [sys.executable, "-m", "shared.cli", "farm", "--connect", f"tls/127.0.0.1:{r.tls_port}",
             "--ca", str(certs / "ca.pem"), "--cert", str(certs / "farm.pem"), "--key", str(certs / "farm.key"),
             "--db", str(db), "--no-live"],
            cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)

        def publish_until(stored, seq0: int) -> bool:
            with robot_client(r) as bus:
                pub = bus.publisher(keys.objects(ROBOT, "cam0"), Objects, qos="block")
                seq = iter(range(seq0, seq0 + 100_000))
                return wait_for(lambda: pub.put(objects_msg(next(seq))) and stored(_rows(db)), 30, step=0.05)

        assert publish_until(lambda rows: len(rows) >= 2, 0), r.text()
        assert r.restart() == 0
        assert r.wait_listening(), r.text()
        # a message sent after the restart (sync ids from 11,000): counting rows instead passed on
        # messages from before it that the farm filed late, and failed when it checked their ids
        assert publish_until(lambda rows: any(row[2] >= 11_000 for row in rows), 10_000), \
            "the farm stored nothing sent after the router restart"
    finally:
        if farm is not None:
            farm.send_signal(signal.SIGTERM)
            out = farm.communicate(timeout=10)[0].decode(errors="replace")
            assert farm.returncode == 0, out
        r.stop()


def test_router_status_names_the_farm_certificate_of_a_live_link(router, robot, certs):
    with tls_client(router, certs, certs):
        def farm_listed() -> bool:
            st = robot.get(keys.status(ROBOT, "router", "0"), Status, 1.0)
            return bool(st) and st[0][1].info["tls_identities"] == ["cabbage-farm"]

        assert wait_for(farm_listed, 10, step=0.2), router.text()
        st = robot.get(keys.status(ROBOT, "router", "0"), Status, 1.0)[0][1]
        kinds = {(d["protocol"], d["whatami"]) for d in st.info["links"]}
        assert ("tls", "client") in kinds and ("tcp", "client") in kinds
    assert wait_for(lambda: "link down" in router.text(), 10)
    assert "(certificate cabbage-farm)" in router.text()


@pytest.mark.parametrize("mode", ["peer", "router"])
def test_the_farm_identity_cannot_publish_as_a_peer_or_a_router_either(router, robot, certs, mode):
    """Access control goes by certificate, not by what the remote says it is."""
    import zenoh

    heard: list[bytes] = []
    zsub = robot.session.declare_subscriber("cabbage/**", lambda s: heard.append(s.payload.to_bytes()))
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps([f"tls/127.0.0.1:{router.tls_port}"]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tls", json.dumps({
        "root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True,
        "connect_certificate": str(certs / "farm.pem"), "connect_private_key": str(certs / "farm.key")}))
    try:
        with zenoh.open(conf) as s:
            assert wait_for(lambda: router.proc.poll() is None and any(
                d["identity"] == "cabbage-farm" for _, st in robot.get(keys.status(ROBOT, "router", "0"), Status, 1.0)
                for d in st.info["links"]), 10), "the farm-identity link never came up"
            for _ in range(20):
                s.put(keys.objects(ROBOT, "cam0"), b"from-the-farm")
                s.put(keys.image(ROBOT, "cam0"), b"from-the-farm")
                time.sleep(0.02)
            time.sleep(0.5)
    finally:
        zsub.undeclare()
    assert b"from-the-farm" not in heard

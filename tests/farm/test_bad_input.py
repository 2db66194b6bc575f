"""Bad input to the farm over real Zenoh: what a robot (or anything on its keys) publishes that is
malformed, on a wrong key, or that the database refuses is counted with its reason and shown in the
summary; what was filed before stays filed, and filing goes on."""

import math

import msgpack
import numpy as np
import zenoh

from services.farm.service import Farm, summary_table
from services.farm.store import ObjectStore
from shared import keys
from shared.bus import ZenohBus
from shared.codec import encode, encoding_of
from shared.schemas import Status
from shared.service import wait_for
from shared.testing import free_port, peer_settings
from tests.farm.test_store import random_objects
from tests.shared.badinput import bad_payloads


def test_bad_objects_are_counted_with_their_reason_and_what_was_stored_stays(tmp_path):
    port = free_port()
    rng = np.random.default_rng(11)
    good = [random_objects(rng, seq, 3, 2_000_000_000 + seq) for seq in range(3)]
    key = keys.objects("r1", "cam0")
    with ZenohBus.open(peer_settings(listen_port=port)) as robot, \
            ZenohBus.open(peer_settings(connect_ports=(port,))) as farm_bus, ObjectStore(tmp_path / "f.sqlite") as db:
        farm = Farm(db)
        try:
            farm.attach(farm_bus.session)
            pubs = {}

            def send(k, payload, enc):
                if k not in pubs:
                    pubs[k] = robot.session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                    assert wait_for(lambda: pubs[k].matching_status.matching, 5.0)
                pubs[k].put(payload, encoding=zenoh.Encoding(enc))

            send(key, encode(good[0]), encoding_of(good[0]))
            assert wait_for(lambda: db.counts() == (1, 3), 5.0)
            other = Status(service="fusion", instance="0", robot="r1", pid=1, uptime_s=0.0)
            for n, (what, (payload, enc, reason)) in enumerate(bad_payloads(good[1], other).items(), start=1):
                send(key, payload, enc)
                assert wait_for(lambda n=n: farm.stats.get("malformed") == n, 5.0), what
                last = farm.stats.reasons()["malformed"]
                assert last.startswith(f"{key}: ") and reason in last, (what, last)
            # a NaN score (the file's score column is NOT NULL): the schema refuses it by name
            doc = msgpack.unpackb(encode(good[1]), raw=False)
            doc["objects"][0]["score"] = math.nan
            send(key, msgpack.packb(doc, use_bin_type=True), encoding_of(good[1]))
            n += 1
            assert wait_for(lambda: farm.stats.get("malformed") == n, 5.0)
            assert "score" in farm.stats.reasons()["malformed"] and "finite number" in farm.stats.reasons()["malformed"]
            # decodes, but cannot be filed: a key that is not an objects key, a number beyond 64 bits
            odd = "cabbage/r1/fusion/cam0/other"
            send(odd, encode(good[1]), encoding_of(good[1]))
            assert wait_for(lambda: farm.stats.get("bad_key") == 1, 5.0)
            assert farm.stats.reasons()["bad_key"].startswith(f"{odd}: not an objects key")
            doc = msgpack.unpackb(encode(good[1]), raw=False)
            doc["objects"][0]["n_points"] = 2**64 - 1
            send(key, msgpack.packb(doc, use_bin_type=True), encoding_of(good[1]))
            assert wait_for(lambda: farm.stats.get("bad_value") == 1, 5.0)
            assert "64-bit integers" in farm.stats.reasons()["bad_value"]
            send(key, encode(good[2]), encoding_of(good[2]))
            assert wait_for(lambda: db.counts() == (2, 6), 5.0)
        finally:
            farm.close()
        assert [r["sync_id"] for r in db.objects()] == [0, 0, 0, 2, 2, 2]
        caption = summary_table(db, farm.stats).caption
        assert "malformed=7" in caption and f"last bad_key: {odd}: not an objects key" in caption


"""Bad input to the fusion service over real Zenoh: frames, detections and odometry that are
malformed or unusable are refused by name and counted in the status; the frame held before them is
still fused when its good detections come."""

import math

import msgpack
import numpy as np

from services.fusion import synthetic as sy
from services.fusion.service import MAX_BOXES, FusionSettings, main
from shared import keys
from shared.codec import encode, encoding_of
from shared.schemas import Header, Objects, Odometry
from shared.service import wait_for
from tests.fusion.test_service import T0, dets_msg, frame_msg, make_scene
from tests.shared.badinput import bad_payloads, running


def _edit(msg, fn) -> bytes:
    """``msg`` encoded, with its msgpack map changed by ``fn`` (what a broken sender could put)."""
    doc = msgpack.unpackb(encode(msg), raw=False)
    fn(doc)
    return msgpack.packb(doc, use_bin_type=True)


def test_bad_frames_detections_and_odometry_are_named_and_the_held_frame_is_still_fused(calib):
    st = FusionSettings(robot="rf", cam="c0", camera_info=str(calib / "camera.yaml"),
                        extrinsic=str(calib / "extrinsic.yaml"), odometry=True)
    k_frame, k_dets, k_odom = keys.frame("rf", "c0"), keys.detections("rf", "c0"), keys.odometry("rf")
    rng, targets, scene = make_scene()
    boxes = [t.box for t in targets]
    pose = Odometry(header=Header(stamp_ns=T0, frame_id="odom"), child_frame_id="livox_frame",
                    position=(0.0, 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0))
    with running("fusion", st, main) as h:
        out: list[Objects] = []
        h.sender.subscribe(keys.objects("rf", "c0"), Objects, out.append, mode="fifo")
        h.put(k_frame, frame_msg(1, sy.scan(scene, rng)))  # held until its detections come
        h.wait_counter("frame.decoded", 1)
        good_frame, good_dets = frame_msg(2, sy.scan(scene, rng)), dets_msg(2, boxes)
        for key, name, good, other in ((k_frame, "frame", good_frame, good_dets),
                                       (k_dets, "detections", good_dets, good_frame),
                                       (k_odom, "odometry", pose, good_dets)):
            for n, (what, (payload, enc, reason)) in enumerate(bad_payloads(good, other).items(), start=1):
                h.send(key, payload, enc)
                last = h.wait_counter(f"{name}.malformed", n).info["last_errors"][f"{name}.malformed"]
                assert last.startswith(f"{key}: ") and reason in last, (what, last)

        # wrong types and NaN inside fields the schema checks
        def int_boxes(d):
            d["boxes"]["__nd__"][0] = "<i4"

        def nan_position(d):
            d["position"][0] = math.nan

        for key, name, good, edit, reason, n in (
                (k_dets, "detections", good_dets, int_boxes, "boxes: dtype int32 where float32", 8),
                (k_odom, "odometry", pose, nan_position, "odometry holds NaN or inf", 7)):
            h.send(key, _edit(good, edit), encoding_of(good))
            last = h.wait_counter(f"{name}.malformed", n).info["last_errors"][f"{name}.malformed"]
            assert last.startswith(f"{key}: ") and reason in last, last

        # decodable but unusable here: too many boxes for the core's memory, a NaN score
        many = dets_msg(1, np.tile(np.asarray(boxes[0], np.float32), (MAX_BOXES + 1, 1)))
        h.put(k_dets, many)
        last = h.wait_counter("rejected.detections", 1).info["last_errors"]["rejected.detections"]
        assert last == f"{k_dets}: detections seq 0: {MAX_BOXES + 1} boxes, more than the {MAX_BOXES} fusion takes"
        nan_score = dets_msg(1, boxes)
        nan_score.scores[1] = np.nan
        h.put(k_dets, nan_score)
        last = h.wait_counter("rejected.detections", 2).info["last_errors"]["rejected.detections"]
        assert last == f"{k_dets}: detections seq 0: a score is NaN or infinite"
        assert not out

        h.put(k_dets, dets_msg(1, boxes))
        assert wait_for(lambda: out, 5.0), h.status().counters
        assert out[0].header.sync_id == 1 and [o.status for o in out[0].objects] == ["ok"] * 3
        for obj, tg in zip(out[0].objects, targets):
            assert np.linalg.norm(np.array(obj.position_lidar) - tg.truth_lidar) < 0.02
        c = h.status().counters
        assert not any(k.endswith("handler_errors") for k in c) and c["objects"] == 1

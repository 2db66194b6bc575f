"""An input on which nothing arrives is warned about with its key (a name differing between two env
files shows as an idle service otherwise); one that receives, or is not expected to, is not."""

import logging
import time

import numpy as np

from shared import keys
from shared.bus import ZenohBus
from shared.fakebus import FakeBus
from shared.schemas import Header, Image
from shared.service import Service, wait_for
from shared.settings import ServiceSettings
from shared.testing import free_port, peer_env, peer_settings, spawn, terminate


def test_only_expected_silent_inputs_are_warned_about(caplog):
    caplog.set_level(logging.WARNING, logger="cabbage.probe")
    bus = FakeBus()
    svc = Service("probe", ServiceSettings(silent_input_s=0.05), bus)
    a, b, c = (keys.image("r1", cam) for cam in ("a", "b", "c"))
    svc.subscribe(a, Image, lambda m: None, name="a")
    svc.subscribe(b, Image, lambda m: None, name="b")
    svc.subscribe(c, Image, lambda m: None, name="c", expect=False)
    img = Image.from_bgr(np.zeros((4, 4, 3), np.uint8), Header(stamp_ns=1, frame_id="x"), "bgr8")
    bus.put(b, img)
    svc.warn_silent_inputs()  # too early: nothing said
    time.sleep(0.06)
    svc.warn_silent_inputs()
    svc.warn_silent_inputs()  # at most once per 30 s per key
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 1 and msgs[0].startswith(f"nothing received on {a} in 0 s: is its publisher running"), msgs
    bus.close()


def test_the_sync_process_names_the_input_that_stays_silent(tmp_path):
    port = free_port()
    log = tmp_path / "sync.log"
    img = Image.from_bgr(np.zeros((8, 8, 3), np.uint8), Header(stamp_ns=time.time_ns(), frame_id="c"), "bgr8")
    # listening first, so that the service is linked from its start and the images reach it at once
    with ZenohBus.open(peer_settings(listen_port=port)) as bus:
        pub = bus.publisher(keys.image("silent", "cam0"), Image)
        proc = spawn(["-m", "services.sync"], peer_env(connect_ports=(port,), CABBAGE_ROBOT="silent",
                                                     CABBAGE_CAM="cam0", CABBAGE_LIDAR="lidar0",
                                                     CABBAGE_SILENT_INPUT_S="2", CABBAGE_STATUS_PERIOD_S="0.2"), log)
        try:
            def cloud_warned():
                pub.put(img)  # the camera is up; the LiDAR's name is not what sync listens to
                return "nothing received on cabbage/silent/lidar/lidar0/cloud" in log.read_text()

            assert wait_for(cloud_warned, 20, step=0.1), log.read_text()
            assert "nothing received on cabbage/silent/camera/cam0/image" not in log.read_text()
            assert terminate(proc)[0] == 0
        finally:
            if proc.poll() is None:
                proc.kill()

"""Bad input to the camera service: a file of its image folder that does not decode is skipped,
counted with its name in the status (read over real Zenoh), and the other frames keep coming."""

import cv2
import numpy as np

from services.camera.service import CameraSettings, main
from shared import keys
from shared.schemas import Image
from shared.service import wait_for
from tests.shared.badinput import running


def test_an_image_file_that_does_not_decode_is_named_in_the_status_and_the_replay_goes_on(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i}.png"), np.full((48, 64, 3), 40 * (i + 1), np.uint8))
    (folder / "1b.png").write_bytes(b"\x89PNG cut short by a full disk")
    st = CameraSettings(robot="rc", cam="c0", source=f"{folder}?fps=50&loop=1", encoding="bgr8")
    with running("camera", st, main) as h:
        got: list[Image] = []
        h.sender.subscribe(keys.image("rc", "c0"), Image, got.append, mode="fifo", depth=256)
        status = h.wait_counter("frames.unreadable", 2)
        assert status.info["last_errors"]["frames.unreadable"] == (
            f"{folder}?fps=50&loop=1: 1b.png does not decode as an image")
        assert wait_for(lambda: len(got) >= 6, 5.0)
        # the three good files, in order, round after round
        levels = [int(img.to_bgr()[0, 0, 0]) for img in got[:6]]
        start = levels.index(40)
        assert levels[start:start + 3] == [40, 80, 120]
        assert h.status().counters["frames.captured"] >= 6

"""The camera refuses a source that cannot work with one line naming it, not a traceback, and says why a
device does not open where the file system can tell."""

import subprocess
import sys

import cv2
import numpy as np
import pytest

from services.camera.sources import OpenCVSource, SourceOpenError, open_source, source_kind
from shared.testing import REPO, peer_env


@pytest.mark.parametrize("source, needle", [
    ("{tmp}/no-such-clip.mp4", "no-such-clip.mp4 is not a file: it does not exist"),
    ("bogus://x", "'bogus://x': not a device index"),
    # a live source is opened (and retried) later: its parameters are checked at start all the same
    ("device:0?width=big", "parameter width='big' is not a number"),
    ("device:0?width=nan", "parameter width='nan' must be a number > 0"),
    ("device:0?width=1e400", "must be a number > 0"),
    ("device:0?widht=1624", "unknown parameter widht for a device (it takes width, height)"),
    ("device:0?width=1624.5", "width=1624.5 is not a whole number"),
    ("device:abc", "device 'abc': give an index (device:0) or a node path (/dev/video0)"),
    ("folder:{tmp}?fps=-1", "parameter fps='-1' must be a number > 0"),
])
def test_unusable_source_is_one_line_exit_2(tmp_path, source, needle):
    env = peer_env(CABBAGE_SOURCE=source.format(tmp=tmp_path), CABBAGE_ROBOT="camerr")
    proc = subprocess.run([sys.executable, "-m", "services.camera"], check=False, cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("camera: camera source ") and needle in last and "CABBAGE_SOURCE" in last, proc.stderr


def test_a_device_that_does_not_open_says_whether_its_node_exists():
    assert source_kind("/dev/v4l/by-id/usb-Cam_0001-video-index0") == "device"  # udev's stable names
    with pytest.raises(SourceOpenError, match=r"could not open it: /dev/video97 does not exist"):
        open_source("97")
    with pytest.raises(SourceOpenError, match=r"/dev/v4l/by-id/usb-none-video-index0 does not exist"):
        open_source("/dev/v4l/by-id/usb-none-video-index0")


def _clip(path, w, h, frames):
    """A black MJPG clip at 10 fps."""
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (w, h))
    for _ in range(frames):
        vw.write(np.zeros((h, w, 3), np.uint8))
    vw.release()
    return path


def test_a_size_the_source_does_not_deliver_is_warned_about(tmp_path, caplog):
    path = _clip(tmp_path / "clip.avi", 160, 120, 3)
    caplog.set_level("INFO", logger="cabbage.camera.sources")
    OpenCVSource("clip", str(path), live=False, width=1624, height=1240).close()
    OpenCVSource("clip", str(path), live=False, width=160).close()
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs == ["camera source 'clip': asked for 1624x1240, it delivers 160x120"], msgs


@pytest.mark.parametrize("query, needle", [
    ("?fps=0", "fps='0' must be a number > 0"),
    ("?fps=-5", "fps='-5' must be a number > 0"),
    ("?fsp=50", "unknown parameter fsp for a file"),
    ("?width=32&loop=1", "unknown parameter width for a file"),
])
def test_replay_parameters_are_checked(tmp_path, query, needle):
    from services.camera.sources import SourceURLError

    path = _clip(tmp_path / "clip.avi", 32, 24, 1)
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((24, 32, 3), np.uint8))
    with pytest.raises(SourceURLError, match=needle):
        open_source(f"file:{path}{query}")
    with pytest.raises(SourceURLError, match=needle.replace("a file", "a folder")):
        open_source(f"folder:{tmp_path}{query}")


@pytest.mark.timeout(60)  # the read below waits for lines; a service that goes quiet ends here
@pytest.mark.parametrize("source", [None, "sim://field?scale=0.1"])
def test_the_log_says_which_source_it_opened_and_warns_of_the_simulator_by_default(source):
    """On a robot with no CABBAGE_SOURCE the camera published the simulated field without a word."""
    env = {k: v for k, v in peer_env(CABBAGE_ROBOT="camsrc").items() if k.upper() != "CABBAGE_SOURCE"}
    if source:
        env["CABBAGE_SOURCE"] = source
    proc = subprocess.Popen([sys.executable, "-m", "services.camera"], cwd=REPO, env=env, stderr=subprocess.PIPE,
                            text=True)
    lines = []
    try:
        for line in proc.stderr:  # up to the line after the source's
            lines.append(line)
            if len(lines) > 1 and "source " in lines[-2]:
                break
    finally:
        proc.terminate()
        proc.wait(10)
    text = "".join(lines)
    want = source or "sim://field"
    assert f"source {want} (sim), frames as jpeg on cabbage/camsrc/camera/cam0/image" in text, text
    assert ("CABBAGE_SOURCE is not set: publishing the simulated field" in text) == (source is None), text

"""Scan pattern coverage, the point source the virtual Mid-40 uses, the sim:// camera source."""

import numpy as np
import pytest

from services.lidar.virtual import FOV_DEG, rosette_directions
from services.sim.bench import scan_coverage
from services.sim.camera import SimCameraSource, open_camera_source, open_point_source, parse_sim_url
from services.sim.errors import RayInputError, SimConfigError
from services.sim.sim import ScenePointSource


def test_scan_fills_the_circular_fov_and_nothing_outside():
    t = np.arange(100_000) * 1e-5  # 1 s at 100,000 points/s
    dirs = rosette_directions(t)
    cov = {d: scan_coverage(dirs[: int(d * 100_000)], 0.5)[0] for d in (0.1, 0.5, 1.0)}
    _, max_deg = scan_coverage(dirs)
    assert max_deg <= FOV_DEG / 2 + 1e-9
    assert cov[0.1] < cov[0.5] < cov[1.0]
    assert cov[1.0] > 0.99  # every 0.5 deg cell of the circle holds a point within a second
    # The coverage measure itself: a pattern confined to half the circle covers about half.
    half = dirs[dirs[:, 1] > 0]
    assert 0.45 < scan_coverage(half, 0.5)[0] < 0.55


def test_point_source_returns_ranges_with_noise_and_reflectivity(small_sim):
    t_ns = 500_000_000 + np.arange(10_000, dtype=np.int64) * 10_000
    dirs = rosette_directions((t_ns - t_ns[0]) * 1e-9)
    exact = small_sim.cast_lidar(dirs, small_sim.scene_time(t_ns))
    src = ScenePointSource(small_sim, range_sigma_m=0.02)
    r, refl = src.cast(dirs, t_ns)
    ok = np.isfinite(r)
    assert ok.mean() > 0.99  # looking down at a field, every ray returns
    err = r[ok] - exact.t[ok]
    assert abs(err.mean()) < 0.002 and 0.018 < err.std() < 0.022
    assert refl.dtype == np.uint8 and (refl[ok] > 0).all()
    # Leaves reflect more at 905 nm than soil.
    assert np.median(refl[ok & (exact.owner >= 0)]) > np.median(refl[ok & (exact.owner == -1)]) + 10


def test_point_source_sky_rays_have_no_return(small_sim):
    src = ScenePointSource(small_sim)
    up = np.array([[0.0, 0.0, 1.0], [0.2, 0.0, 1.0]])  # LiDAR frame: up and back-up at 35 deg pitch
    r, refl = src.cast(up / np.linalg.norm(up, axis=1, keepdims=True), np.array([0, 0], np.int64))
    assert np.isnan(r).all() and (refl == 0).all()


def test_point_source_rejects_bad_input_by_name(small_sim):
    src = ScenePointSource(small_sim)
    with pytest.raises(RayInputError, match="dirs"):
        src.cast(np.zeros((5, 2)), np.zeros(5, np.int64))
    with pytest.raises(RayInputError, match="t"):
        src.cast(np.ones((5, 3)), np.zeros(4, np.int64))


def test_point_source_accounts_for_the_robot_moving_during_a_scan(small_sim):
    """The same directions fired 0.1 s later meet the soil 5 cm further along (0.5 m/s)."""
    d = rosette_directions(np.arange(400) * 1e-4)
    a = small_sim.cast_lidar(d, 0.2)
    b = small_sim.cast_lidar(d, 0.3)
    dw = d @ small_sim.kin.R_world_lidar.T
    pa = small_sim.kin.lidar_origin(0.2) + a.t[:, None] * dw
    pb = small_sim.kin.lidar_origin(0.3) + b.t[:, None] * dw
    soil = (a.owner == -1) & (b.owner == -1)
    assert soil.sum() > 100
    assert np.median(pb[soil, 0] - pa[soil, 0]) == pytest.approx(0.05, abs=0.003)


def test_sim_url_parsing():
    cfg, opts = parse_sim_url("sim://field?seed=4&stage=0.8&speed=0.3&fps=5&scale=0.5&start_ns=7&rows=3&length=6")
    assert (cfg.seed, cfg.field.stage, cfg.robot.speed_mps, cfg.field.rows, cfg.field.length_m) == (4, 0.8, 0.3, 3, 6.0)
    assert opts == {"fps": 5.0, "scale": 0.5, "start_ns": 7, "readout_ms": 15.0}
    for bad in ("sim://forest", "sim://field?colour=red", "sim://field?stage=2", "sim://field?fps=0", "file:x"):
        with pytest.raises(SimConfigError):
            parse_sim_url(bad)


@pytest.mark.parametrize("url, reason", [
    ("sim://field?fps=", "no value for fps"),  # fell back to 10 fps without a word
    ("sim://field?seed=", "no value for seed"),
    ("sim://field?fps=5&fps=7", "fps given twice"),
    ("sim://field?seed=-1", "seed"),
    ("sim://field?weeds=nan", "weeds_per_m2"),
])
def test_a_scene_url_that_would_be_misread_is_named(url, reason):
    with pytest.raises(SimConfigError, match=reason):
        parse_sim_url(url)


@pytest.mark.parametrize("section", ["field: null", "robot: fast"])
def test_a_config_section_that_is_not_a_mapping_is_named(tmp_path, section):
    (tmp_path / "cfg.yaml").write_text(section + "\n")
    key = "stage=0.7" if section.startswith("field") else "speed=0.3"
    with pytest.raises(SimConfigError, match="must be a mapping"):  # was a TypeError traceback
        parse_sim_url(f"sim://field?config={tmp_path / 'cfg.yaml'}&{key}")


class _Clock:
    def __init__(self, now):
        self.now = now
        self.slept = []

    def __call__(self):
        return self.now

    def sleep(self, s):
        self.slept.append(s)
        self.now += int(s * 1e9)


def test_camera_source_stamps_frames_on_the_scene_time_grid(small_sim):
    clock = _Clock(small_sim.start_ns + 1_234_000_000)
    src = SimCameraSource(small_sim, fps=10, scale=0.2, clock=clock, sleep=clock.sleep, readout_ms=15)
    f0 = src.read()
    assert f0.stamp_ns == small_sim.start_ns + 1_200_000_000 and not clock.slept  # handed over at 1.215 s
    f1 = src.read()  # drawn ahead, handed over 15 ms after its instant
    assert f1.stamp_ns == f0.stamp_ns + 100_000_000 and clock.now == f1.stamp_ns + 15_000_000
    assert sum(clock.slept) == pytest.approx(0.081, abs=1e-6)
    clock.now += 350_000_000  # the consumer stalled
    f2 = src.read()
    assert f2.stamp_ns == f1.stamp_ns + 300_000_000 and src.skipped == 2  # 1.4 s and 1.5 s never shown
    assert (f0.index, f1.index, f2.index) == (0, 1, 2)
    # The frame shows the scene at its stamp: same boxes as a direct render at that scene time.
    direct = src.renderer.render(float(small_sim.scene_time(f2.stamp_ns)))
    np.testing.assert_array_equal(direct.bgr, f2.bgr)
    # The camera service draws pixels only; the labelled boxes come when asked for.
    assert src.last_frame.boxes == [] and direct.boxes
    src_t = SimCameraSource(small_sim, fps=10, scale=0.2, clock=clock, sleep=clock.sleep, readout_ms=15,
                            with_truth=True)
    f3 = src_t.read()
    again = src_t.renderer.render(float(small_sim.scene_time(f3.stamp_ns)))
    np.testing.assert_array_equal(again.bgr, f3.bgr)
    assert [b.xyxy for b in src_t.last_frame.boxes] == [b.xyxy for b in again.boxes] and again.boxes


def _timed_renders(src, clock, durations_ms):
    """Make each drawing of ``src`` take the next of ``durations_ms`` on ``clock``; returns the start times."""
    starts, draw, todo = [], src.renderer.render, list(durations_ms)

    def render(t_s, **kw):
        starts.append(clock.now)
        clock.now += int(todo.pop(0) * 1e6)
        return draw(t_s, **kw)

    src.renderer.render = render
    return starts


def test_camera_source_draws_just_in_time_for_its_hand_over(small_sim):
    # The drawing starts the slowest recent drawing x 1.5 + 10 ms before the hand-over, not right
    # after the previous frame left (when the stack is busy with that frame).
    clock = _Clock(small_sim.start_ns + 1_216_000_000)
    src = SimCameraSource(small_sim, fps=10, scale=0.2, clock=clock, sleep=clock.sleep, readout_ms=15)
    starts = _timed_renders(src, clock, [30, 20, 30, 20])
    f0 = src.read()  # nothing timed yet: drawn at once (and late: 1.216 s + 30 ms)
    assert starts[0] == small_sim.start_ns + 1_216_000_000 and f0.stamp_ns == small_sim.start_ns + 1_200_000_000
    hand_over = [f0.stamp_ns + k * 100_000_000 + 15_000_000 for k in (1, 2, 3)]
    for k, lead_ms in enumerate([55, 55, 55]):  # max(30, 20, ...) ms x 1.5 + 10 ms
        f = src.read()
        assert starts[k + 1] == hand_over[k] - lead_ms * 1_000_000
        assert f.stamp_ns + 15_000_000 == hand_over[k] == clock.now  # handed over on time, not early
    assert src.lead_ns() == 55_000_000 and src.skipped == 0


def test_camera_source_draws_at_once_when_a_drawing_would_not_fit(small_sim):
    clock = _Clock(small_sim.start_ns + 1_216_000_000)
    src = SimCameraSource(small_sim, fps=10, scale=0.2, clock=clock, sleep=clock.sleep, readout_ms=15)
    starts = _timed_renders(src, clock, [80, 10, 10])
    src.read()  # an 80 ms drawing: 80 x 1.5 + 10 ms is over a period, so the lead is the period
    assert src.lead_ns() == 100_000_000
    f1 = src.read()  # started at once (1.296 s), handed over at 1.315 s
    assert starts[1] == small_sim.start_ns + 1_296_000_000 and clock.now == f1.stamp_ns + 15_000_000
    src.render_ns.clear()
    src.render_ns.extend([10_000_000] * SimCameraSource.RENDER_HISTORY)  # the slow one aged out
    f2 = src.read()
    assert starts[2] == f2.stamp_ns + 15_000_000 - 25_000_000


def test_camera_and_point_source_share_one_scene():
    url = "sim://field?seed=9&rows=3&length=5&scale=0.2"
    cam = open_camera_source(url)
    pts = open_point_source(url)
    assert cam.sim is pts.sim
    f = cam.read()
    assert f.bgr.shape == (248, 325, 3)
    cam.close()

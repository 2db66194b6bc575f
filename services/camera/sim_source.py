"""``sim://`` frames: the field simulator's camera, rendered on the host clock.

``sim://field?fps=5&seed=0&start_ns=0&scale=1&delay_ms=0&config=sim.yaml``

The simulator maps host time to scene time (``services.sim.sim.FieldSim.scene_time``), so a frame
rendered for host instant ``h`` shows the robot where the virtual Mid-40 sees it at ``h``: both
sensors agree without talking to each other. Frames are released on a fixed schedule; each is
rendered for its slot (the middle of the exposure) and stamped ``slot + delay_ms``, the way a real
camera's host stamp trails the exposure by its readout and transfer. Set the camera service's
``stamp_offset_ms`` to the same delay to get the exposure instant back.

Rendering a full 1624 x 1240 frame takes a few hundred ms on a small CPU: a rate the renderer cannot
hold shows up as late frames (the schedule skips ahead rather than bursting).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from services.camera.sources import Frame, Pacer, SourceOpenError, SourceURLError

_PARAMS = {"fps", "seed", "start_ns", "scale", "delay_ms", "config"}


class SimCameraSource:
    """A :class:`~services.camera.sources.FrameSource` over ``FieldSim`` renders (never ends)."""

    live = False  # a model, not a device: nothing to reopen

    def __init__(self, url: str, *, fps: float = 5.0, seed: int | None = None, start_ns: int = 0,
                 scale: float = 1.0, delay_ms: float = 0.0, config: dict[str, Any] | None = None,
                 clock: Callable[[], int] = time.time_ns):
        try:
            from services.sim.config import SimConfig
            from services.sim.render import CameraRenderer
            from services.sim.sim import FieldSim
        except ImportError as exc:
            raise SourceOpenError(url, f"the field simulator is not available ({exc})") from exc
        self.url = url
        doc = dict(config or {})
        if seed is not None:
            doc["seed"] = int(seed)
        try:
            cfg = SimConfig.model_validate(doc)
        except ValueError as exc:
            raise SourceOpenError(url, f"invalid simulator config: {exc}") from exc
        if not 0 < scale <= 1:
            raise SourceURLError(url, f"scale={scale} must be in (0, 1]")
        self.sim = FieldSim(cfg, start_ns=start_ns)
        intr = cfg.rig.intrinsics if scale == 1 else cfg.rig.intrinsics.scaled(scale)
        self._renderer = CameraRenderer(self.sim.scene, intrinsics=intr)
        self.intrinsics = intr
        self._pacer = Pacer(fps, clock=clock)
        self._delay_ns = round(delay_ms * 1e6)
        self._index = 0

    @property
    def late(self) -> int:
        return self._pacer.late

    def read(self) -> Frame:
        slot = self._pacer.wait()
        frame = self._renderer.render(float(self.sim.scene_time(slot)), with_truth=False)
        self._index += 1
        return Frame(frame.bgr, slot + self._delay_ns, self._index - 1)

    def close(self) -> None:
        pass


def open_sim_source(url: str, fps: float | None = None) -> SimCameraSource:
    """Parse a ``sim://`` URL (parameters in the module docstring) and build the source."""
    import yaml

    parts = urlsplit(url)
    q = {k: v[-1] for k, v in parse_qs(parts.query).items()}
    unknown = set(q) - _PARAMS
    if unknown:
        raise SourceURLError(url, f"unknown parameter(s) {sorted(unknown)}; known: {sorted(_PARAMS)}")
    config = None
    if "config" in q:
        path = Path(q["config"]).expanduser()
        try:
            config = yaml.safe_load(path.read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise SourceOpenError(url, f"simulator config {path} unreadable ({exc})") from exc
        if not isinstance(config, dict):
            raise SourceOpenError(url, f"simulator config {path} is not a mapping")
    try:
        kw = {"fps": float(q.get("fps", fps or 5.0)), "seed": int(q["seed"]) if "seed" in q else None,
              "start_ns": int(q.get("start_ns", 0)), "scale": float(q.get("scale", 1.0)),
              "delay_ms": float(q.get("delay_ms", 0.0))}
    except ValueError as exc:
        raise SourceURLError(url, f"bad parameter value ({exc})") from exc
    return SimCameraSource(url, config=config, **kw)

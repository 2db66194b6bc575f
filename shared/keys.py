"""The one table of Zenoh key expressions.

Every key the stack uses is built here; no other module spells a key by hand. A key names the robot
first so that one router can carry several robots and a farm server can subscribe to
``cabbage/*/fusion/**``.
"""

from __future__ import annotations

import os
import re
import socket

ROOT = "cabbage"
# What a service is called in its keys unless CABBAGE_ROBOT / CABBAGE_INSTANCE say otherwise
# (shared.settings.ServiceSettings; the healthcheck reads them without importing the settings).
DEFAULT_ROBOT = "robot1"
DEFAULT_INSTANCE = "0"
# An instance name a process makes for itself, ``<hostname>-<pid>``: replicas started from one
# definition (``docker compose up --scale detector=3``) share their environment, and a container's
# hostname is its own. Services that may run several replicas take it (the detector); the
# healthcheck, run in the same container, finds the one of its host.
AUTO_INSTANCE = "auto"

_SEGMENT = re.compile(r"^[A-Za-z0-9_.\-]+$")
_NOT_SEGMENT = re.compile(r"[^A-Za-z0-9_.\-]")  # what a key segment cannot hold


def host_prefix() -> str:
    """What every name :data:`AUTO_INSTANCE` makes on this host starts with: ``<hostname>-``."""
    return (_NOT_SEGMENT.sub("-", socket.gethostname()) or "host") + "-"


def auto_instance(pid: int | None = None) -> str:
    """The instance name :data:`AUTO_INSTANCE` gives process ``pid`` (default: this one) on this host."""
    return f"{host_prefix()}{os.getpid() if pid is None else pid}"


def is_auto_of_this_host(instance: str) -> bool:
    """Whether ``instance`` is a name :func:`auto_instance` gives on this host."""
    prefix = host_prefix()
    return instance.startswith(prefix) and instance[len(prefix):].isdigit()


class KeyError_(ValueError):
    """A key segment would make an invalid or ambiguous key expression."""


def is_segment(value: str) -> bool:
    """Whether ``value`` can stand as one segment of a key (a robot, service, instance or sensor name)."""
    return bool(_SEGMENT.fullmatch(str(value)))


def _seg(name: str, value: str) -> str:
    value = str(value)
    if not is_segment(value):
        raise KeyError_(f"{name}={value!r}: key segments may hold only letters, digits, '_', '-' and '.'")
    return value


def image(robot: str, cam: str) -> str:
    """Camera images (`Image`)."""
    return f"{ROOT}/{_seg('robot', robot)}/camera/{_seg('cam', cam)}/image"


def cloud(robot: str, lidar: str) -> str:
    """LiDAR point-cloud frames on host time (`PointCloud`)."""
    return f"{ROOT}/{_seg('robot', robot)}/lidar/{_seg('lidar', lidar)}/cloud"


def clock(robot: str, lidar: str) -> str:
    """LiDAR clock-conversion state (`ClockState`)."""
    return f"{ROOT}/{_seg('robot', robot)}/lidar/{_seg('lidar', lidar)}/clock"


def frame(robot: str, cam: str) -> str:
    """Synchronised image + cloud (`SyncedFrame`)."""
    return f"{ROOT}/{_seg('robot', robot)}/sync/{_seg('cam', cam)}/frame"


def detections(robot: str, cam: str) -> str:
    """2D detections of a synced frame (`Detections`)."""
    return f"{ROOT}/{_seg('robot', robot)}/detector/{_seg('cam', cam)}/detections"


def objects(robot: str, cam: str) -> str:
    """3D objects from fusion (`Objects`)."""
    return f"{ROOT}/{_seg('robot', robot)}/fusion/{_seg('cam', cam)}/objects"


def alive(robot: str, service: str, instance: str) -> str:
    """Liveliness token of one service instance."""
    return f"{ROOT}/{_seg('robot', robot)}/alive/{_seg('service', service)}/{_seg('instance', instance)}"


def status(robot: str, service: str, instance: str) -> str:
    """Status queryable of one service instance (`Status`)."""
    return f"{ROOT}/{_seg('robot', robot)}/{_seg('service', service)}/{_seg('instance', instance)}/status"


def odometry(robot: str) -> str:
    """The robot's odometry (`Odometry`): from its base controller, or the simulator's."""
    return f"{ROOT}/{_seg('robot', robot)}/odometry"


def sim_truth(robot: str) -> str:
    """Simulator ground truth (`SimTruth`)."""
    return f"{ROOT}/{_seg('robot', robot)}/sim/truth"


# Wildcards used by tools that look at the whole fleet.
def all_alive(robot: str = "*") -> str:
    """Every liveliness token (of one robot, or of all with ``*``)."""
    return f"{ROOT}/{robot}/alive/**"


def all_status(robot: str = "*") -> str:
    """Every status queryable (of one robot, or of all with ``*``)."""
    return f"{ROOT}/{robot}/*/*/status"


def service_alive(robot: str, service: str) -> str:
    """The liveliness tokens of every instance of one service."""
    return f"{ROOT}/{_seg('robot', robot)}/alive/{_seg('service', service)}/*"


def service_status(robot: str, service: str) -> str:
    """The status queryables of every instance of one service."""
    return f"{ROOT}/{_seg('robot', robot)}/{_seg('service', service)}/*/status"


def all_objects(robot: str = "*") -> str:
    """What a farm server subscribes to: every fusion output."""
    return f"{ROOT}/{robot}/fusion/**"


def parse_alive(key: str) -> tuple[str, str, str]:
    """Split a liveliness key into (robot, service, instance)."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[2] != "alive":
        raise KeyError_(f"{key!r} is not a liveliness key")
    return parts[1], parts[3], parts[4]

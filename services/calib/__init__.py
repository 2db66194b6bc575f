"""Calibration tools: camera intrinsics (chessboard, Zhang's method) and targetless camera-LiDAR
extrinsics (3D edges of the cloud aligned to image edges), with a visual check overlay.

A set of tools, not a streaming service: the pure cores (:mod:`.intrinsics`, :mod:`.extrinsics`,
:mod:`.pcd`, :mod:`.overlay`) open no socket; :mod:`.live` collects views, clouds and synced frames
from the bus for the ``--from-key`` options of ``cabbage calib``.
"""

"""Synthetic chessboard views for the intrinsics tests: a board of known geometry seen by a known
pinhole camera, each square filled as its projected quadrilateral (no distortion, so straight
edges stay straight)."""

from __future__ import annotations

import cv2
import numpy as np

from services.calib.intrinsics import Board

K_TRUE = np.array([[620.0, 0.0, 318.0], [0.0, 620.0, 242.0], [0.0, 0.0, 1.0]])
SIZE = (640, 480)


def render_board(board: Board, rvec, tvec, K: np.ndarray = K_TRUE, size: tuple[int, int] = SIZE,
                 noise: float = 2.0, seed: int = 0) -> np.ndarray:
    """Grey image of the board (inner corners board.cols x board.rows) at pose (rvec, tvec)."""
    w, h = size
    img = np.full((h, w), 235, np.uint8)
    s = board.square_m
    # cols + 1 by rows + 1 squares (the inner corners plus one square each side), on a white margin.
    margin = np.array([[-2, -2, 0], [board.cols + 1, -2, 0], [board.cols + 1, board.rows + 1, 0],
                       [-2, board.rows + 1, 0]], np.float64) * s
    quad, _ = cv2.projectPoints(margin, np.asarray(rvec, float), np.asarray(tvec, float), K, None)
    cv2.fillConvexPoly(img, np.round(quad.reshape(-1, 2) * 16).astype(np.int32), 250, cv2.LINE_AA, 4)
    for i in range(-1, board.cols):
        for j in range(-1, board.rows):
            if (i + j) % 2:
                continue
            sq = np.array([[i, j, 0], [i + 1, j, 0], [i + 1, j + 1, 0], [i, j + 1, 0]], np.float64) * s
            p, _ = cv2.projectPoints(sq, np.asarray(rvec, float), np.asarray(tvec, float), K, None)
            cv2.fillConvexPoly(img, np.round(p.reshape(-1, 2) * 16).astype(np.int32), 20, cv2.LINE_AA, 4)
    if noise > 0:
        rng = np.random.default_rng(seed)
        img = np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
    return img


def centred_pose(board: Board, distance: float, rx: float = 0.0, ry: float = 0.0, shift=(0.0, 0.0)):
    """A pose that puts the board's centre on the optical axis (plus ``shift`` metres) at ``distance``."""
    R, _ = cv2.Rodrigues(np.array([rx, ry, 0.0]))
    centre = np.array([(board.cols - 1) / 2 * board.square_m, (board.rows - 1) / 2 * board.square_m, 0.0])
    t = np.array([shift[0], shift[1], distance]) - R @ centre
    return cv2.Rodrigues(R)[0].ravel(), t


def view_set(board: Board, n: int = 8) -> list[np.ndarray]:
    """``n`` varied views (tilts, shifts, distances) of the board."""
    poses = [(0.45, 0.0, 0.0, (0.0, 0.0)), (0.5, 0.35, 0.0, (0.03, 0.0)), (0.5, -0.35, 0.1, (-0.03, 0.02)),
             (0.55, 0.0, 0.4, (0.0, -0.03)), (0.55, 0.2, -0.4, (0.02, 0.03)), (0.42, -0.3, -0.3, (0.0, 0.0)),
             (0.6, 0.3, 0.3, (-0.05, -0.02)), (0.48, -0.1, 0.45, (0.04, 0.01))]
    out = []
    for k, (d, rx, ry, sh) in enumerate(poses[:n]):
        rvec, tvec = centred_pose(board, d, rx, ry, sh)
        out.append(render_board(board, rvec, tvec, seed=k))
    return out

"""Queries on the privileged scene (``LiberoEnv.privileged()``): what is in the way, how high, what is under.

Pure functions of the point clouds, shared by grasp planning, placing and pushing: they decide where the
palm and the fingers would touch something, never how to move.
"""
from __future__ import annotations

import numpy as np

from .geometry import PALM_ABOVE, PALM_HALF, TIP_BELOW, in_box


def others(priv: dict, exclude: set[str]) -> np.ndarray:
    """The surface points of every object but ``exclude`` (the obstacles)."""
    pts = [o["points"] for n, o in priv["objects"].items() if n not in exclude]
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def ground(priv: dict) -> float:
    """The lowest bottom of any movable object: the table top."""
    return float(min(o["aabb_min"][2] for o in priv["objects"].values() if not o["fixture"]))


def reach(priv: dict, pos: np.ndarray) -> float:
    """Horizontal distance from the robot's base."""
    return float(np.linalg.norm(pos[:2] - priv["robot_base"][:2]))


def palm_cost(obstacles: np.ndarray, grip_pos: np.ndarray, angle: float) -> int:
    """Obstacle points the palm (and the wrist above it) would touch with the grip site at grip_pos."""
    z = grip_pos[2]
    return int(in_box(obstacles, grip_pos, angle, (PALM_HALF[0] + 0.006, PALM_HALF[1] + 0.006),
                      z + PALM_ABOVE - 0.004, z + 0.14).sum())


def finger_room(obstacles: np.ndarray, center: np.ndarray, u: np.ndarray, z: float, start: float) -> float:
    """Free distance along +u from center, beyond ``start``, before an obstacle at finger height."""
    d = obstacles[:, :2] - center[:2]
    v = np.array([-u[1], u[0]])
    along, across = d @ u, d @ v
    m = (np.abs(across) < 0.018) & (along > start) & (obstacles[:, 2] > z - TIP_BELOW - 0.006) & \
        (obstacles[:, 2] < z + PALM_ABOVE)
    return float(along[m].min()) if m.any() else np.inf


def finger_hits(points: np.ndarray, grip: np.ndarray, angle: float, side: float) -> bool:
    """Would the open finger on ``side`` (+1 / -1 along the closing axis) overlap any of points?"""
    u = np.array([np.cos(angle), np.sin(angle)])
    center = grip[:2] + side * 0.051 * u
    return bool(in_box(points, center, angle, (0.014, 0.012), grip[2] - TIP_BELOW - 0.003,
                       grip[2] + PALM_ABOVE).any())


def path_height(priv: dict, start: np.ndarray, goal: np.ndarray, exclude: set[str], half_width: float) -> float:
    """Highest obstacle point within half_width of the xy segment start -> goal."""
    Q = others(priv, exclude)
    if not len(Q):
        return ground(priv)
    s, g = start[:2], goal[:2]
    d = g - s
    L = float(np.linalg.norm(d))
    rel = Q[:, :2] - s
    if L < 1e-6:
        dist = np.linalg.norm(rel, axis=1)
    else:
        t = np.clip(rel @ d / L ** 2, 0.0, 1.0)
        dist = np.linalg.norm(rel - t[:, None] * d, axis=1)
    near = Q[dist < half_width]
    return float(near[:, 2].max()) if len(near) else ground(priv)


def support_and_overhang(zs: np.ndarray, height: float) -> tuple[float, float]:
    """Given the heights of everything over an object's footprint, the surface it would rest on (the top of
    the lowest layer) and the underside of whatever hangs over it (inf if nothing)."""
    if not len(zs):
        return -np.inf, np.inf
    zs = np.sort(zs)
    gaps = np.nonzero(np.diff(zs) > height + 0.008)[0]
    if not len(gaps):
        return float(zs[-1]), np.inf
    return float(zs[gaps[0]]), float(zs[gaps[0] + 1])


def under(Q: np.ndarray, foot_xy: np.ndarray, cell: float = 0.012) -> np.ndarray:
    """Mask of points Q lying over the footprint (xy points) of an object, on a cell grid."""
    key = lambda xy: np.floor(xy[:, 0] / cell).astype(np.int64) * 1_000_003 + np.floor(xy[:, 1] / cell).astype(np.int64)
    return np.isin(key(Q[:, :2]), np.unique(key(foot_xy)))


def target_xy(priv: dict, target: str, src: str | None = None, spots: dict | None = None) -> np.ndarray:
    """Where src's body goes: the target object's / site's centre, plus src's share of a crowded site
    (``spots``, the expert's, filled by ``place.share_sites`` and ``place.place``)."""
    if target in priv["objects"]:
        xy = priv["objects"][target]["pos"][:2].copy()
    else:
        xy = priv["sites"][target]["pos"][:2].copy()
    return xy + (spots or {}).get((src, target), 0.0)

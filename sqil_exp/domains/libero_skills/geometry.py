"""The Panda hand's geometry and the rotation helpers every skill plans with.

Gripper model (Panda in robosuite, measured in the grip-site frame with the hand pointing down): fingers close
along the grip site's x axis, 7.6 cm apart when open; the finger pads span 0.4 cm below to 1.2 cm above the grip
site, the fingertips end 0.9 cm below it and the palm starts 3.1 cm above it (its footprint is about 21 x 7 cm).
Kept in one place so that grasp, place and push agree on what the hand touches.
"""
from __future__ import annotations

import numpy as np

OPEN, CLOSE = -1.0, 1.0
MAX_PINCH = 0.066          # widest cross-section grasped between the fingers (opening is 0.076)
PALM_ABOVE = 0.031         # palm bottom above the grip site
TIP_BELOW = 0.009          # fingertips below the grip site
PALM_HALF = (0.11, 0.04)   # palm half extents (along the closing axis, across it)
PUSH_TILT = 0.5            # rad: a hand pushing a drawer shut leans its fingertips into the push
WRIST_LIMIT = 2.4          # |q7| we let the Panda's last joint reach (its range is +-2.90; the map is not exactly 1:1)


def rot_err(R_des: np.ndarray, R: np.ndarray) -> np.ndarray:
    """World-frame axis-angle taking R to R_des."""
    E = R_des @ R.T
    cos = np.clip((np.trace(E) - 1.0) / 2.0, -1.0, 1.0)
    ang = np.arccos(cos)
    if ang < 1e-6:
        return np.zeros(3)
    axis = np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    n = np.linalg.norm(axis)
    if n < 1e-6:        # 180 degrees: any axis perpendicular works, take the column decomposition
        w, v = np.linalg.eigh((E + np.eye(3)) / 2.0)
        axis = v[:, np.argmax(w)]
        return axis * ang
    return axis / n * ang


def down_mat(angle: float) -> np.ndarray:
    """Grip-site orientation pointing down with the closing axis at ``angle`` (rad) in the xy plane."""
    c, s = np.cos(angle), np.sin(angle)
    return np.column_stack([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def rotate(R: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """R turned by ``angle`` (rad) about the world-frame ``axis`` (Rodrigues)."""
    k = axis / np.linalg.norm(axis)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return (np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * K @ K) @ R


def closing_angle(R: np.ndarray) -> float:
    """The angle (rad, in the xy plane) of the closing axis of a hand pointing down."""
    x = R[:, 0]
    return float(np.arctan2(x[1], x[0]))


def wrap_pi(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def wrist_equivalent(angle: float, current: float, q7: float, reserve: float = 0.0,
                     dazimuth: tuple[float, ...] = (0.0,)) -> float:
    """The closing angle equivalent to ``angle`` (mod pi: the gripper is symmetric) that the wrist can reach.
    With the hand pointing down, its yaw is about (q1 + q3 + q5) - q7: turning the hand by +d moves the last joint
    by about -d, and carrying it (same yaw) to a place whose azimuth around the robot base differs by +e moves
    the last joint by about +e.  Keep q7 inside its range at every pose to visit (``dazimuth``: their azimuth
    changes from now), also after the further ``reserve`` turn a skill adds (twisting a knob); among those,
    the smallest turn."""
    cands = [current + wrap_pi(angle - current) + k * np.pi for k in (-2, -1, 0, 1, 2)]

    def worst(c):
        q = [q7 - (c - current) + e for e in dazimuth]
        return max(abs(x) for x in q + [q[-1] - reserve])

    ok = [c for c in cands if worst(c) <= WRIST_LIMIT]
    if ok:
        return min(ok, key=lambda c: abs(c - current))
    return min(cands, key=worst)


def horizontal_mat(approach: np.ndarray, current: np.ndarray, flat: bool = False) -> np.ndarray:
    """Hand pointing along ``approach`` (horizontal), fingers closing vertically -- or, ``flat``, sideways, the
    palm then standing only 4 cm above and below the grip site; the closer of the two such orientations."""
    z = approach / np.linalg.norm(approach)
    side = np.cross(z, [0.0, 0.0, 1.0]) if flat else np.array([0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    best = None
    for x in (side, -side):
        R = np.column_stack([x, np.cross(z, x), z])
        e = np.linalg.norm(rot_err(R, current))
        if best is None or e < best[0]:
            best = (e, R)
    return best[1]


def width_along(xy: np.ndarray, angle: float) -> tuple[float, float, float, float]:
    """(width along angle, width across, centre offset along, centre offset across) of points xy."""
    u = np.array([np.cos(angle), np.sin(angle)])
    v = np.array([-u[1], u[0]])
    a, b = xy @ u, xy @ v
    return np.ptp(a), np.ptp(b), (a.max() + a.min()) / 2, (b.max() + b.min()) / 2


def in_box(points: np.ndarray, center: np.ndarray, angle: float, half: tuple[float, float],
           zlo: float, zhi: float) -> np.ndarray:
    """Mask of points inside the box centred at center (xy), rotated by angle, with z in [zlo, zhi]."""
    d = points[:, :2] - center[:2]
    u = np.array([np.cos(angle), np.sin(angle)])
    v = np.array([-u[1], u[0]])
    return (np.abs(d @ u) <= half[0]) & (np.abs(d @ v) <= half[1]) & (points[:, 2] >= zlo) & (points[:, 2] <= zhi)

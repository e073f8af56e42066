"""Grasp planning: where to close the fingers on an object, top-down, from its surface points.

Three kinds, tried in order: a *pinch* across the narrowest cross-section the fingers fit (bottles, boxes),
a *rim* grasp with one finger inside a wide container's wall (bowls, mugs, the basket), and, for wide closed
objects, a *part* grasp on a handle (``grasp_parts``).  Every candidate is scored on what the open fingers
and the palm would hit and on how far the wrist must turn (so it never runs into its joint limit).
"""
from __future__ import annotations

import numpy as np

from .geometry import MAX_PINCH, closing_angle, width_along, wrist_equivalent
from .grasp_parts import sampled_grasps
from .scene import finger_hits, finger_room, others, palm_cost, reach


class Grasp:
    """A planned top-down grasp: grip-site position and closing-axis angle."""

    def __init__(self, pos: np.ndarray, angle: float, kind: str, offset: np.ndarray):
        self.pos, self.angle, self.kind = np.asarray(pos, float), float(angle), kind
        self.offset = offset      # grip position minus object body position at planning time (world frame)

    def __repr__(self):
        return f"Grasp({self.kind}, pos={np.round(self.pos, 3)}, angle={np.degrees(self.angle):.0f}deg)"


def plan_grasp(env, priv: dict, name: str, place_xy: np.ndarray | None = None, reserve: float = 0.0) -> Grasp:
    """Top-down grasp of object ``name``; ``place_xy`` (where its body will be put down) lets the choice
    favour grasps that keep the arm within easy reach at both ends; ``reserve``: a wrist turn the skill will
    add after grasping."""
    obj = priv["objects"][name]
    q7 = float(priv["arm_qpos"][6])
    az = lambda xy: float(np.arctan2(xy[1] - priv["robot_base"][1], xy[0] - priv["robot_base"][0]))
    az0 = az(priv["eef_pos"])
    dazs = lambda g: (az(g) - az0,) if place_xy is None else \
        (az(g) - az0, az(place_xy + (g[:2] - obj["pos"][:2])) - az0)
    P = obj["points"]
    top, bottom = float(P[:, 2].max()), float(P[:, 2].min())
    obstacles = others(priv, {name})
    current = closing_angle(priv["eef_mat"])
    cands = []
    # pinch grasp: as deep as the palm allows on tall objects, mid-height (above the support) on flat ones;
    # what matters is the cross-section the pads would close on
    gz = max(bottom + 0.013, top - 0.022)
    band = P[(P[:, 2] > gz - 0.012) & (P[:, 2] < gz + 0.016)]
    band = band if len(band) >= 4 else P
    band_w = min(width_along(band[:, :2], a)[0] for a in np.linspace(0, np.pi, 36, endpoint=False))
    if band_w <= MAX_PINCH:
        for a in np.linspace(0, np.pi, 36, endpoint=False):
            w, w2, ca, cb = width_along(band[:, :2], a)
            if w > MAX_PINCH:
                continue
            u, v = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
            center = np.r_[u * ca + v * cb, gz]
            # each open finger reaches 6.4 cm (+5 mm margin) from the centre
            room = min(finger_room(obstacles, center, s * np.r_[u], gz, 0.0) for s in (1.0, -1.0))
            # a finger landing on something is worse than the palm brushing a neighbour
            bad = 1000 * int(room < 0.069) + palm_cost(obstacles, center, a)
            turn = abs(wrist_equivalent(a, current, q7, dazimuth=dazs(center)) - current)
            # prefer: collision-free, narrow, fingers on the long sides (w2 large), little wrist turn
            cands.append((bad, w - 0.2 * min(w2 - w, 0.03) + 0.01 * turn, a, center, "pinch"))
    if not cands or (band_w > MAX_PINCH - 0.01 and min(c[0] for c in cands) > 0):
        # rim grasp (bowls and other wide containers): one finger inside, one outside the wall; if the scene
        # is close to the wall, slide the grasp inwards so the outer finger fits (the wall is then pushed
        # against the inner finger when closing)
        c = (P[:, :2].max(0) + P[:, :2].min(0)) / 2
        d = P[:, :2] - c
        dirs = np.linspace(-np.pi, np.pi, 36, endpoint=False)
        radii = np.array([float((d @ np.array([np.cos(a), np.sin(a)])).max()) for a in dirs])
        r_typ = float(np.median(radii))
        for a, r in zip(dirs, radii):
            u = np.array([np.cos(a), np.sin(a)])
            along, across = d @ u, d @ np.array([-u[1], u[0]])
            # the wall on this side (the object may be tilted: use the local rim height)
            wall = (along > r - 0.012) & (np.abs(across) < 0.02)
            if not wall.any():
                wall = along > r - 0.012
            gz = max(float(P[wall, 2].max()) - 0.015, bottom + 0.011)
            room = finger_room(obstacles, np.r_[c, gz], u, gz, r)
            rho = min(r - 0.004, room - 0.069)      # outer finger spans rho + [0.038, 0.064]
            if rho < r - 0.03:
                continue
            g = np.r_[c + rho * u, gz]
            # the inner finger must go into empty space (a bowl, a mug), not onto a closed top
            if finger_hits(P, g, a, -1.0):
                continue
            bad = palm_cost(obstacles, g, a)
            turn = abs(wrist_equivalent(a, current, q7, dazimuth=dazs(g)) - current)
            far = reach(priv, g)
            if place_xy is not None:
                far = max(far, reach(priv, place_xy + (g[:2] - obj["pos"][:2])))
            # the Panda gets awkward beyond ~0.72 m from its base with the hand pointing down
            # stay off handles and spouts (sides that stick out beyond the typical radius)
            pref = 0.5 * (r - 0.004 - rho) + 0.5 * far + 3.0 * max(0.0, far - 0.72) + 0.01 * turn \
                + 2.0 * abs(r - r_typ)
            cands.append((bad, pref, a, g, "rim"))
    if not cands or min(c[0] for c in cands) > 0:
        # wide and closed (a moka pot): look for any part the fingers can close on, e.g. a handle
        cands += sampled_grasps(env, priv, name, obstacles, current)
    if not cands:      # nothing fits: a centred top-down grasp, the best we can do
        c = np.r_[(P[:, :2].max(0) + P[:, :2].min(0)) / 2, max(bottom + 0.013, top - 0.022)]
        cands.append((9999, 0.0, current, c, "fallback"))
    cands.sort(key=lambda c: (c[0], c[1]))
    bad, _, a, g, kind = cands[0]
    return Grasp(g, wrist_equivalent(a, current, q7, reserve, dazs(g)), kind + ("?" if bad else ""),
                 g - obj["pos"])

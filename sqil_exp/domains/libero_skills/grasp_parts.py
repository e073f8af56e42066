"""Part grasps: top-down pinches sampled over an object's footprint, for objects too wide to take whole.

The moka pot is the case: too wide for a pinch and closed on top (no rim), it is held by its handle.  The
search is brute force over a 1 cm grid and 12 closing angles, so it only runs when the cheaper pinch and
rim grasps find nothing collision-free.
"""
from __future__ import annotations

import numpy as np

from .geometry import MAX_PINCH, PALM_ABOVE, PALM_HALF, in_box, wrist_equivalent
from .scene import finger_hits


def sampled_grasps(env, priv: dict, name: str, obstacles: np.ndarray, current: float) -> list:
    """Top-down pinches sampled over the object's footprint: the pads must close on a narrow part of the
    object (at most MAX_PINCH wide), the open fingers and the palm must touch nothing; as deep as the
    palm allows.  Finds handles of pots and similar parts a whole-object grasp cannot take.  Candidates as
    ``plan_grasp`` ranks them: (bad, preference, angle, grip position, "part")."""
    q7 = float(priv["arm_qpos"][6])
    obj = priv["objects"][name]
    P = env.object_points(name.split("::")[0]) if "::" not in name else obj["points"]
    allpts = np.concatenate([P, obstacles]) if len(obstacles) else P
    lo, hi = P[:, :2].min(0), P[:, :2].max(0)
    out = []
    for x in np.arange(lo[0], hi[0] + 1e-9, 0.01):
        for y in np.arange(lo[1], hi[1] + 1e-9, 0.01):
            xy = np.array([x, y])
            near = P[np.linalg.norm(P[:, :2] - xy, axis=1) < 0.012]
            if not len(near):
                continue
            for a in np.linspace(0, np.pi, 12, endpoint=False):
                u, v = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
                # deepest grip height the palm allows over this footprint
                palm = in_box(allpts, xy, a, (PALM_HALF[0], PALM_HALF[1]), -np.inf, np.inf)
                gz = float(allpts[palm, 2].max()) - PALM_ABOVE + 0.004 if palm.any() else float(P[:, 2].min())
                gz = max(gz, float(P[:, 2].min()) + 0.013)
                g = np.r_[xy, gz]
                d = P[:, :2] - xy
                along, across = d @ u, d @ v
                pad = (np.abs(across) < 0.009) & (P[:, 2] > gz - 0.005) & (P[:, 2] < gz + 0.012) & \
                    (np.abs(along) < 0.066)
                if pad.sum() < 3:
                    continue
                span = along[pad]
                if span.max() - span.min() > MAX_PINCH or np.abs(span).max() > 0.036:
                    continue
                if np.ptp(across[pad]) < 0.012:           # the pads must be covered, not grazed
                    continue
                if finger_hits(allpts, g, a, 1.0) or finger_hits(allpts, g, a, -1.0):
                    continue
                offc = abs(span.max() + span.min()) / 2       # material off-centre: pushed when closing
                dist = float(np.linalg.norm(xy - obj["pos"][:2]))
                turn = abs(wrist_equivalent(a, current, q7) - current)
                # thin parts (handles) are held firmly; a wide strip near the opening is not
                width = float(span.max() - span.min())
                out.append((0, offc + width + 0.2 * dist + 0.01 * turn, a,
                            np.r_[xy + u * (span.max() + span.min()) / 2, gz], "part"))
    return out

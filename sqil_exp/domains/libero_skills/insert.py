"""Insert: put a mug into an enclosure through its side opening (the microwave), by its handle.

A top-down grasp cannot reach in under the enclosure's top, so the hand goes in horizontally, pointing
into the opening, and pinches the handle's outer bar: only the fingers enter, the palm stays outside.
"""
from __future__ import annotations

import numpy as np

from .door import opening
from .geometry import CLOSE, OPEN, horizontal_mat


def insert(ex, src: str, region: str):
    """Put a mug into an enclosure through its side opening (the microwave). The hand, horizontal and pointing
    in, pinches the handle's outer bar, so only the fingers go in and the palm stays below the enclosure's
    top; the mug goes in until its handle is 2 cm inside the front (clear of the door), and is set down."""
    p = ex.pf()
    out, front = opening(p, region)
    obj = p["objects"][src]
    P = obj["points"]
    rim = P[P[:, 2] > P[:, 2].max() - 0.01][:, :2]
    axis_xy = (rim.max(0) + rim.min(0)) / 2
    r = float(np.max(np.linalg.norm(rim - axis_xy, axis=1)))
    handle = P[np.linalg.norm(P[:, :2] - axis_xy, axis=1) > r + 0.005]
    if not len(handle):
        raise NotImplementedError(f"{src} has no handle to hold it by through {region}'s opening")
    hdir = handle[:, :2].mean(0) - axis_xy
    if hdir @ out[:2] < 0.7 * np.linalg.norm(hdir):
        raise NotImplementedError(f"{src}'s handle does not face {region}'s opening; turning it is not scripted")
    proj = handle @ out
    bar = handle[proj > proj.max() - 0.008]            # the handle's outer bar
    grip = np.r_[(bar[:, :2].max(0) + bar[:, :2].min(0)) / 2, (handle[:, 2].max() + handle[:, 2].min()) / 2]
    reach = float((grip[:2] - axis_xy) @ out[:2])      # how far the bar is ahead of the mug's axis
    R = horizontal_mat(-out, p["eef_mat"], flat=True)
    s = p["sites"][region]
    goal_axis = s["pos"][:2] - (s["pos"][:2] @ out[:2]) * out[:2] + (front - 0.02 - reach) * out[:2]
    walls = p["objects"][s["parent"]]["points"]
    under = walls[(np.linalg.norm(walls[:, :2] - goal_axis, axis=1) < r) & (walls[:, 2] < s["pos"][2])]
    lift = float(under[:, 2].max()) + 0.02 - float(P[:, 2].min())   # mug bottom 2 cm over the floor inside
    ex.say(f"insert {src} into {region} (open towards {out[:2]}): handle bar {np.round(grip, 3)}, "
           f"mug axis to {np.round(goal_axis, 3)}, lift {lift:.3f}")
    start = p["eef_pos"]
    high = max(start[2], float(P[:, 2].max()) + 0.1)
    behind = grip + 0.10 * out
    yield from ex.move(np.r_[start[:2], high], None, OPEN, tol=0.02, max_steps=30, settle=0.02)
    yield from ex.move(np.r_[behind[:2], high], R, OPEN, tol=0.015, rot_tol=0.08, max_steps=80, settle=0.015)
    yield from ex.move(behind, R, OPEN, tol=0.008, max_steps=50, settle=0.01)
    yield from ex.move(lambda q: q["objects"][src]["pos"] + (grip - obj["pos"]), R, OPEN, tol=0.004,
                       max_steps=50, speed=0.5, settle=0.003)
    yield from ex.gripper(CLOSE, steps=10)
    q = ex.p()
    yield from ex.move(q["eef_pos"] + np.r_[0, 0, lift], R, CLOSE, tol=0.008, max_steps=40, settle=0.01)
    q = ex.p()
    goal = q["eef_pos"] + np.r_[goal_axis - axis_xy, 0.0]     # the grip goes where the mug's axis goes
    yield from ex.move(goal + 0.12 * out, R, CLOSE, tol=0.01, max_steps=80, settle=0.015)
    yield from ex.move(goal, R, CLOSE, tol=0.006, max_steps=80, speed=0.5, settle=0.005)
    yield from ex.move(goal - np.r_[0, 0, lift - 0.008], R, CLOSE, tol=0.005, max_steps=30, speed=0.4,
                       settle=0.004)
    yield from ex.gripper(OPEN, steps=8)
    q = ex.p()
    ex.say(f"set {src} down at {np.round(q['objects'][src]['pos'], 3)}")
    yield from ex.move(q["eef_pos"] + 0.14 * out, R, OPEN, tol=0.015, max_steps=40, settle=0.03)

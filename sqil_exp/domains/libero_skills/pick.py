"""Pick: grasp an object top-down and lift it, checking that it came along.

The approach cruises above everything between the hand and the object (the palm is 21 cm long), descends
on the grasp point as the object is *now* (it may have been nudged), closes, slides out from under an
overhang if the object sits in an open drawer, and lifts 6 cm: if the object did not rise with the hand,
the fingers open again and the caller may retry.
"""
from __future__ import annotations

import numpy as np

from .geometry import CLOSE, OPEN, PALM_HALF, TIP_BELOW, down_mat
from .grasp import plan_grasp
from .scene import others, path_height, target_xy


def pick(ex, src: str, target: str | None = None):
    """Generator of actions; returns whether ``src`` is held.  ``target``: where it will be put (the grasp is
    chosen to keep both ends within reach)."""
    priv = ex.pf()
    g = plan_grasp(ex.env, priv, src, None if target is None else target_xy(priv, target, src, ex.spots))
    ex.say(f"pick {src}: {g}")
    R = down_mat(g.angle)
    obj0 = priv["objects"][src]
    top = float(obj0["aabb_max"][2])
    start = priv["eef_pos"]
    # cruise over everything between here and the object, palm clear of it
    cruise = path_height(priv, start, g.pos, {src}, PALM_HALF[0]) + 0.04 - TIP_BELOW
    cruise = max(cruise, top + 0.06, g.pos[2] + 0.08)
    if start[2] < cruise - 0.02:
        yield from ex.move(np.r_[start[:2], cruise], None, OPEN, tol=0.03, max_steps=40, settle=0.05)
    yield from ex.move(lambda p: np.r_[p["objects"][src]["pos"][:2] + g.offset[:2], cruise], R, OPEN,
                       tol=0.012, rot_tol=0.25, max_steps=100, settle=0.015)
    # descend on the (tracked) grasp point
    yield from ex.move(lambda p: p["objects"][src]["pos"] + g.offset, R, OPEN, tol=0.004,
                       max_steps=60, speed=0.6, settle=0.003)
    p = ex.p()
    ex.say(f"at grasp: eef {np.round(p['eef_pos'], 3)} want {np.round(p['objects'][src]['pos'] + g.offset, 3)} "
           f"obj {np.round(p['objects'][src]['pos'], 3)}")
    yield from ex.gripper(CLOSE, steps=10)
    p = ex.p()
    ex.say(f"closed: fingers {np.round(p['gripper_qpos'], 4)} obj {np.round(p['objects'][src]['pos'], 3)}")
    # anything overhanging the object (a cabinet top over a drawer)? slide out from under it first
    p = ex.pf()
    shift = escape_overhang(p, src)
    if shift is not None:
        ex.say(f"sliding {np.round(shift, 3)} out from under an overhang")
        yield from ex.move(p["eef_pos"] + shift, R, CLOSE, tol=0.004, max_steps=30, speed=0.4)
    # lift a little and check the object comes along
    z0 = float(ex.p()["objects"][src]["pos"][2])
    p = ex.p()
    lift = p["eef_pos"] + np.array([0, 0, 0.06])
    yield from ex.move(lift, R, CLOSE, tol=0.015, max_steps=30, settle=0.03)
    p = ex.p()
    fingers = float(np.sum(np.abs(p["gripper_qpos"])))
    held = p["objects"][src]["pos"][2] - z0 > 0.025 and fingers > 0.003
    ex.say(f"lifted: eef {np.round(p['eef_pos'], 3)} object rose {p['objects'][src]['pos'][2] - z0:.3f} "
           f"fingers {fingers:.4f}")
    if not held:
        yield from ex.gripper(OPEN, steps=8)
        p = ex.p()
        yield from ex.move(p["eef_pos"] + np.array([0, 0, 0.05]), R, OPEN, tol=0.01, max_steps=20)
    return held


def escape_overhang(priv: dict, name: str) -> np.ndarray | None:
    """Horizontal shift that moves the object's footprint out from under obstacles above it (a cabinet top
    over an open drawer), limited by the free room around the object; None if nothing overhangs."""
    obj = priv["objects"][name]
    P = obj["points"]
    c = (P[:, :2].max(0) + P[:, :2].min(0)) / 2
    radius = float(np.max(np.linalg.norm(P[:, :2] - c, axis=1)))
    Q = others(priv, {name})
    top, bottom = float(P[:, 2].max()), float(P[:, 2].min())
    above = Q[(Q[:, 2] > top - 0.004) & (Q[:, 2] < top + 0.2)]
    over = above[np.linalg.norm(above[:, :2] - c, axis=1) < radius - 0.002]
    if not len(over):
        return None
    e = (c - over[:, :2]).sum(0)
    e = e / (np.linalg.norm(e) + 1e-9)
    need = 0.05
    for s in np.arange(0.0025, 0.05, 0.0025):
        if not (np.linalg.norm(above[:, :2] - (c + s * e), axis=1) < radius + 0.004).any():
            need = s + 0.004
            break
    # room: the nearest obstacle beside the object (drawer walls) in that direction
    side = Q[(Q[:, 2] > bottom + 0.004) & (Q[:, 2] < top)]
    d = side[:, :2] - c
    along, across = d @ e, d @ np.array([-e[1], e[0]])
    m = (np.abs(across) < radius * 0.7) & (along > 0)
    room = float(along[m].min()) - radius - 0.004 if m.any() else np.inf
    return np.r_[max(0.0, min(need, room)) * e, 0.0]

"""Pick-and-place: carry a held object over its target and set it down at the right height.

``(On a b)`` and ``(In a region)`` goals: the object goes to the target object's centre or to a free spot of
the region site (on the drawer floor, not its front panel; each of several objects sharing a site gets its
own spot).  It is released 1.2 cm above the surface under its footprint, with the palm clear of the rest.
"""
from __future__ import annotations

import numpy as np

from .geometry import CLOSE, OPEN, PALM_ABOVE, PALM_HALF, closing_angle, in_box
from .pick import pick
from .scene import ground, others, path_height, support_and_overhang, target_xy, under


def pick_place(ex, src: str, target: str, relation: str):
    """Pick ``src`` (three attempts), then place it ``relation`` (on / in) ``target``."""
    for attempt in range(3):
        ok = yield from pick(ex, src, target)
        if ok:
            break
        ex.say(f"grasp of {src} failed (attempt {attempt + 1})")
    else:
        return
    yield from place(ex, src, target, relation)


def place(ex, src: str, target: str, relation: str):
    priv = ex.pf()
    R = priv["eef_mat"].copy()
    angle = closing_angle(R)
    obj = priv["objects"][src]
    hang = float(priv["eef_pos"][2] - obj["aabb_min"][2])       # object bottom below the grip site
    radius = float(np.max(np.linalg.norm(obj["points"][:, :2] - obj["pos"][:2], axis=1)))
    if target in priv["sites"] and (src, target) not in ex.spots:
        ex.spots[(src, target)] = free_spot(priv, src, target) - priv["sites"][target]["pos"][:2]
    goal_xy = target_xy(priv, target, src, ex.spots)
    # cruise: object bottom and palm above everything on the way
    path_top = path_height(priv, priv["eef_pos"], np.r_[goal_xy, 0], {src}, max(radius, PALM_HALF[0]))
    cruise = max(path_top + 0.03 + hang, priv["eef_pos"][2])
    ex.say(f"place {src} {relation} {target}: hang={hang:.3f} cruise={cruise:.3f}")

    def above(p):
        o = p["objects"][src]
        return np.r_[p["eef_pos"][:2] + (target_xy(p, target, src, ex.spots) - o["pos"][:2]), cruise]

    if priv["eef_pos"][2] < cruise - 0.03:
        yield from ex.move(np.r_[priv["eef_pos"][:2], cruise], R, CLOSE, tol=0.03, max_steps=40, settle=0.05)
    yield from ex.move(above, R, CLOSE, tol=0.012, max_steps=80, settle=0.01)
    # release height: object bottom just above the support under it, palm and fingers above the rest
    p = ex.pf()
    Q = others(p, {src})
    foot = Q[under(Q, p["objects"][src]["points"][:, :2] + (goal_xy - p["objects"][src]["pos"][:2]))]
    support, overhang = support_and_overhang(foot[:, 2], float(np.ptp(p["objects"][src]["points"][:, 2])))
    support = support if len(foot) else ground(p)
    eef_goal = p["eef_pos"][:2] + (goal_xy - p["objects"][src]["pos"][:2])
    palm = Q[in_box(Q, eef_goal, angle, PALM_HALF, -np.inf, np.inf)]
    palm_top = float(palm[:, 2].max()) if len(palm) else ground(p)
    release = max(support + 0.012 + hang, palm_top + 0.012 - PALM_ABOVE)
    ex.say(f"release at z={release:.3f} (support {support:.3f}, palm obstacles {palm_top:.3f})")

    def down(p):
        o = p["objects"][src]
        return np.r_[p["eef_pos"][:2] + (target_xy(p, target, src, ex.spots) - o["pos"][:2]), release]

    yield from ex.move(down, R, CLOSE, tol=0.005, max_steps=80, speed=0.6, settle=0.003)
    yield from ex.gripper(OPEN, steps=8)
    p = ex.p()
    yield from ex.move(p["eef_pos"] + np.array([0, 0, 0.08]), R, OPEN, tol=0.02, max_steps=30, settle=0.05)


def free_spot(priv: dict, src: str, site: str) -> np.ndarray:
    """Where in a region site to put src's body: a spot (inside the inner 70 % of the site) on the lowest
    support -- the drawer floor, not the drawer's front panel -- preferring nothing overhead, then the centre."""
    s = priv["sites"][site]
    if s["size"] is None:
        return s["pos"][:2].copy()
    half = np.abs(s["mat"] @ s["size"])[:2] * 0.7
    obj = priv["objects"][src]
    foot = obj["points"][:, :2] - obj["pos"][:2]
    height = float(np.ptp(obj["points"][:, 2]))
    Q = others(priv, {src})
    best = None
    for dx in np.linspace(-half[0], half[0], 9):
        for dy in np.linspace(-half[1], half[1], 9):
            xy = s["pos"][:2] + np.array([dx, dy])
            support, over = support_and_overhang(Q[under(Q, foot + xy), 2], height)
            cost = (round(support, 2), over < np.inf, float(np.hypot(dx, dy)))
            if best is None or cost < best[0]:
                best = (cost, xy)
    return best[1]


def share_sites(priv: dict, steps: list, spots: dict) -> None:
    """Several objects going *on* one region site (two moka pots on a stove): give each its own spot (into
    ``spots``), spread across the site along the world axis (x or y) that keeps their footprints (as they will
    be carried, top-down without turning) farthest apart."""
    by_site: dict[str, list[str]] = {}
    for skill, args in steps:
        if skill == "pick_place" and args[2] == "on" and args[1] in priv["sites"]:
            by_site.setdefault(args[1], []).append(args[0])
    for site, srcs in by_site.items():
        if len(srcs) < 2 or priv["sites"][site]["size"] is None:
            continue
        half = np.abs(priv["sites"][site]["mat"] @ priv["sites"][site]["size"])[:2]
        feet = [priv["objects"][s]["points"][:, :2] - priv["objects"][s]["pos"][:2] for s in srcs]
        best = None
        for axis in (0, 1):
            offs = []
            for k in range(len(srcs)):
                o = np.zeros(2)
                o[axis] = np.linspace(-0.75, 0.75, len(srcs))[k] * half[axis]     # body stays inside the site
                offs.append(o)
            gap = min(float(np.min(np.linalg.norm((feet[i] + offs[i])[:, None] - (feet[k] + offs[k])[None],
                                                 axis=2)))
                      for i in range(len(srcs)) for k in range(i + 1, len(srcs)))
            if best is None or gap > best[0]:
                best = (gap, offs)
        for src, off in zip(srcs, best[1]):
            spots[(src, site)] = off

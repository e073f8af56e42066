"""Drawers (and other slide-jointed regions): find the handle, pull it open, push it shut.

A region site such as ``wooden_cabinet_1_top_region`` moves with a slide joint; the handle is the front
1.8 cm of the drawer's body, and the opening direction is the joint axis pointing away from the closed end
of its range.  Open / closed are the object's own BDDL predicates (``is_open`` / ``is_close``), so the skill
stops exactly where the goal checker agrees.
"""
from __future__ import annotations

import numpy as np

from .geometry import CLOSE, OPEN, PUSH_TILT, closing_angle, down_mat, horizontal_mat, rotate, wrist_equivalent


def drawer_joint(priv: dict, region: str) -> tuple[str, dict] | None:
    """The slide / hinge joint that moves a region site (a drawer, a door), if any."""
    site = priv["sites"].get(region)
    if site and site["joints"]:
        return next(iter(site["joints"].items()))
    obj = priv["objects"].get(region)
    if obj and obj["joints"]:
        return next(iter(obj["joints"].items()))
    return None


def _owner(env, priv: dict, region: str):
    return env.inner.get_object(priv["sites"][region]["parent"] if region in priv["sites"] else region)


def is_open(env, priv: dict, region: str) -> bool:
    name, j = drawer_joint(priv, region)
    return bool(_owner(env, priv, region).is_open(j["qpos"]))


def is_closed(env, priv: dict, region: str) -> bool:
    name, j = drawer_joint(priv, region)
    return bool(_owner(env, priv, region).is_close(j["qpos"]))


def handle_points(priv: dict, region: str) -> tuple[np.ndarray, np.ndarray, str]:
    """(surface points of a drawer's handle -- the front 1.8 cm of the drawer --, opening direction, joint)."""
    jname, j = drawer_joint(priv, region)
    parent = priv["sites"][region]["parent"] if region in priv["sites"] else region
    obj = priv["objects"][parent]
    lo, hi = j["range"]
    # the drawer opens towards the end of its range farther from the closed position (the range end near 0)
    sign = -1.0 if abs(lo) > abs(hi) else 1.0
    d = sign * j["axis"]
    d[2] = 0.0
    d /= np.linalg.norm(d)
    pts = obj["points"][obj["point_body"] == j["body"]]
    proj = pts @ d
    return pts[proj > proj.max() - 0.018], d, jname


def handle(priv: dict, region: str) -> tuple[np.ndarray, np.ndarray, str]:
    """(handle centre, opening direction (unit, horizontal), joint name) of a drawer."""
    pts, d, jname = handle_points(priv, region)
    return (pts.max(0) + pts.min(0)) / 2, d, jname


def handle_reach(priv: dict, region: str, side: np.ndarray, finger: float = 0.012) -> float:
    """How far from the handle's centre, along the horizontal unit vector ``side``, closed fingers still
    push on the handle (its half-length less a finger's half-width; 0 for a knob)."""
    pts, _, _ = handle_points(priv, region)
    along = pts @ side
    return max(0.0, (along.max() - along.min()) / 2 - finger)


def open_drawer(ex, region: str):
    """Grip the handle with the hand horizontal, pull along the opening direction until the drawer is open."""
    p = ex.pf()
    if is_open(ex.env, p, region):
        return
    h, d, jname = handle(p, region)
    R = horizontal_mat(-d, p["eef_mat"])
    ex.say(f"open {region}: handle {np.round(h, 3)} pull along {np.round(d, 2)}")
    start = p["eef_pos"]
    pre = h + 0.10 * d
    yield from ex.move(np.r_[start[:2], max(start[2], h[2] + 0.12)], None, OPEN, tol=0.02, max_steps=30,
                       settle=0.02)
    yield from ex.move(pre + np.array([0, 0, 0.03]), R, OPEN, tol=0.015, rot_tol=0.08, max_steps=80,
                       settle=0.015)
    yield from ex.move(h + 0.004 * d, R, OPEN, tol=0.005, max_steps=50, speed=0.7, settle=0.005)
    yield from ex.gripper(CLOSE, steps=8)
    # pull until the drawer counts as open (with a little margin)
    for _ in range(80):
        p = ex.p()
        if is_open(ex.env, p, region) and abs(ex.joint_now(jname)) > 0.152:
            break
        yield ex.servo(p, p["eef_pos"] + 0.04 * d, R, CLOSE, speed=0.8)
    ex.say(f"drawer {jname} at {ex.joint_now(jname):.3f}")
    yield from ex.gripper(OPEN, steps=8)
    p = ex.p()
    # back off and up; the next skill turns the hand down again on its way
    yield from ex.move(p["eef_pos"] + 0.06 * d + np.array([0, 0, 0.04]), R, OPEN, tol=0.015, max_steps=30,
                       settle=0.03)


def close_drawer(ex, region: str):
    """Push the handle with the closed fingers, the hand pointing down and leaning into the push."""
    p = ex.pf()
    if is_closed(ex.env, p, region):
        return
    h, d, jname = handle(p, region)
    angle = wrist_equivalent(float(np.arctan2(d[1], d[0])) + np.pi / 2, closing_angle(p["eef_mat"]),
                             float(p["arm_qpos"][6]))
    # the fingertips lead into the push (turning about side by +PUSH_TILT tips the hand's axis towards -d), so
    # the wrist and forearm trail back from the cabinet front: pointing straight down, the forearm met a
    # bottom drawer's cabinet top 3-4 cm before the drawer closed
    side = np.array([-d[1], d[0], 0.0])
    R = rotate(down_mat(angle), side, PUSH_TILT)
    # closed fingers ~1 cm in front of the handle bar, at the robot's end of it: the forearm keeps clear of
    # the cabinet's top
    side *= np.sign(side @ (p["robot_base"] - h)) or 1.0
    contact = h + 0.03 * d + handle_reach(p, region, side) * side
    ex.say(f"close {region}: push at {np.round(contact, 3)} along {np.round(-d, 2)}")
    start = p["eef_pos"]
    high = max(start[2], h[2] + 0.10)
    yield from ex.move(np.r_[start[:2], high], None, CLOSE, tol=0.02, max_steps=30, settle=0.02)
    yield from ex.move(np.r_[contact[:2] + 0.03 * d[:2], high], R, CLOSE, tol=0.01, max_steps=80)
    yield from ex.move(np.r_[contact[:2] + 0.03 * d[:2], h[2]], R, CLOSE, tol=0.006, max_steps=50, speed=0.6)
    for _ in range(120):
        p = ex.p()
        if is_closed(ex.env, p, region) and ex.joint_now(jname) > 0.002:
            break
        # the drawer is heavily damped: keep the set-point well ahead so the arm pushes hard enough
        yield ex.servo(p, np.r_[p["eef_pos"][:2] - 0.06 * d[:2], h[2]], R, CLOSE, speed=1.0)
    ex.say(f"drawer {jname} at {ex.joint_now(jname):.3f}")
    p = ex.p()
    yield from ex.move(p["eef_pos"] + np.r_[0.04 * d[:2], 0.08], R, CLOSE, tol=0.015, max_steps=30)

"""Enclosures with a hinged door (the microwave): find the door and the open side, swing the door shut.

A door is a hinged part reaching over 10 cm from its axis (a stove's knob is hinged too, and smaller).
Closing pushes the door's outer face along its arc, re-aimed every step as the door turns.  Opening a
hinged door is not scripted (the plan raises ``NotImplementedError`` naming it).
"""
from __future__ import annotations

import numpy as np

from .geometry import CLOSE, closing_angle, down_mat, wrist_equivalent


def door(priv: dict, name: str | None) -> tuple[str, dict] | None:
    """The hinge joint of an object's door (the microwave's), if it has one: a hinged part reaching over
    10 cm from its axis (a stove's knob is hinged too, and smaller)."""
    obj = priv["objects"].get(name) or {}
    for k, j in obj.get("joints", {}).items():
        part = obj["points"][obj["point_body"] == j["body"]][:, :2] - j["anchor"][:2]
        if j["type"] == "hinge" and len(part) and np.linalg.norm(part, axis=1).max() > 0.10:
            return k, j
    return None


def opening(priv: dict, region: str) -> tuple[np.ndarray, float]:
    """(unit horizontal vector ``out`` through the open side of the enclosure holding ``region``, and where its
    front face is along ``out``): of the four ways out of the region's centre, the one with no wall in it."""
    s = priv["sites"][region]
    parent = priv["objects"][s["parent"]]
    _, hinged = door(priv, s["parent"])
    walls = parent["points"][parent["point_body"] != hinged["body"]]
    rel = walls - s["pos"]
    best = None
    for axis in (0, 1):
        tube = rel[(np.abs(rel[:, 1 - axis]) < 0.04) & (np.abs(rel[:, 2]) < 0.04)]
        for sign in (1.0, -1.0):
            n = int(np.sum(tube[:, axis] * sign > 0))
            if best is None or n < best[0]:
                best = (n, np.eye(3)[axis] * sign)
    out = best[1]
    return out, float(np.max(walls @ out))


def close_door(ex, name: str):
    """Swing a hinged door shut: the hand, pointing down with closed fingers and its narrow side to the door,
    pushes the door's outer face three quarters of the way out from the hinge, along the arc (re-aimed
    and turned with the door every step) until the door is shut."""
    p = ex.pf()
    jname, j = door(p, name)
    obj = ex.env.inner.get_object(name)
    if obj.is_close(ex.joint_now(jname)):
        return
    lo, hi = j["range"]
    closed = hi if abs(hi) < abs(lo) else lo
    leaf = p["objects"][name]["points"][p["objects"][name]["point_body"] == j["body"]]
    anchor, q0, up = j["anchor"][:2], j["qpos"], float(np.sign(j["axis"][2]))
    arm = leaf[:, :2] - anchor
    e0 = arm.mean(0) / np.linalg.norm(arm.mean(0))
    rho = 0.75 * float(np.max(np.linalg.norm(arm, axis=1)))
    z, top = float(leaf[:, 2].min()) + 0.05, float(leaf[:, 2].max())
    spin = float(np.sign(closed - q0)) * up             # +1: the door shuts turning counter-clockwise

    def frame(qpos: float) -> tuple[np.ndarray, np.ndarray]:
        """(unit direction hinge -> door, unit direction the door's face moves in as it shuts)."""
        th = (qpos - q0) * up
        e = np.array([np.cos(th) * e0[0] - np.sin(th) * e0[1], np.sin(th) * e0[0] + np.cos(th) * e0[1]])
        return e, spin * np.array([-e[1], e[0]])

    def hand(q):
        e, _ = frame(ex.joint_now(jname))
        return down_mat(wrist_equivalent(float(np.arctan2(e[1], e[0])), closing_angle(q["eef_mat"]),
                                         float(q["arm_qpos"][6])))

    def behind(q):
        e, t = frame(ex.joint_now(jname))
        return np.r_[anchor + rho * e - 0.06 * t, z]

    ex.say(f"close {name}: push its door {rho:.2f} m out from the hinge, along the arc")
    start = p["eef_pos"]
    high = max(start[2], top + 0.06)
    yield from ex.move(np.r_[start[:2], high], None, CLOSE, tol=0.02, max_steps=30, settle=0.02)
    yield from ex.move(lambda q: np.r_[behind(q)[:2], high], hand, CLOSE, tol=0.012, rot_tol=0.1,
                       max_steps=80, settle=0.015)
    yield from ex.move(behind, hand, CLOSE, tol=0.008, max_steps=50, settle=0.01)
    for _ in range(200):
        q = ex.p()
        now = ex.joint_now(jname)
        if obj.is_close(now):
            break
        e, t = frame(now)
        yield ex.servo(q, np.r_[anchor + rho * e + 0.05 * t, z], hand(q), CLOSE, speed=0.8)
    ex.say(f"door {jname} at {ex.joint_now(jname):.3f}")
    q = ex.p()
    _, t = frame(ex.joint_now(jname))
    yield from ex.move(q["eef_pos"] + np.r_[-0.06 * t, 0.06], None, CLOSE, tol=0.015, max_steps=30)

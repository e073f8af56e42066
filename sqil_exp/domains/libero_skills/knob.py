"""Turn on: twist a stove's knob about its hinge until the stove counts as on.

The knob's raised grip bar is pinched like any small object (``plan_grasp`` on a view of the scene in
which the bar is the object and the dial ring and the stove are obstacles), with the wrist turn the twist
will add reserved, so the last joint stays inside its range.
"""
from __future__ import annotations

import numpy as np

from .geometry import CLOSE, OPEN, down_mat
from .grasp import plan_grasp


def turn_on(ex, name: str):
    """Twist a knob about its hinge: pinch it, turn the wrist, let go."""
    p = ex.pf()
    jname, j = next((k, v) for k, v in p["objects"][name]["joints"].items() if v["type"] == "hinge")
    obj = ex.env.inner.get_object(name)
    pts, body = p["objects"][name]["points"], p["objects"][name]["point_body"]
    knob = pts[body == j["body"]]
    grip = knob[:, 2] > knob[:, 2].max() - 0.03          # the raised grip bar on top of the dial
    # plan a pinch of the grip bar, everything else (the dial ring, the stove) being an obstacle
    view = {**p, "objects": {**{k: v for k, v in p["objects"].items() if k != name},
                             name + "::knob": {**p["objects"][name], "points": knob[grip]},
                             name + "::rest": {**p["objects"][name], "points": np.concatenate(
                                 [pts[body != j["body"]], knob[~grip]])}}}
    sign = 1.0 if j["axis"][2] > 0 else -1.0      # +qpos turns counter-clockwise about +z
    g = plan_grasp(ex.env, view, name + "::knob", reserve=sign * 1.0)
    ex.say(f"turn on {name}: {g}, axis {np.round(j['axis'], 2)}")
    R = down_mat(g.angle)
    start = p["eef_pos"]
    high = max(start[2], g.pos[2] + 0.10)
    yield from ex.move(np.r_[start[:2], high], None, OPEN, tol=0.02, max_steps=30, settle=0.02)
    yield from ex.move(np.r_[g.pos[:2], high], R, OPEN, tol=0.01, max_steps=80)
    yield from ex.move(g.pos, R, OPEN, tol=0.004, max_steps=50, speed=0.6, settle=0.003)
    yield from ex.gripper(CLOSE, steps=10)
    hold = ex.p()["eef_pos"].copy()
    angle = g.angle
    for _ in range(60):
        if obj.turn_on(ex.joint_now(jname)) and ex.joint_now(jname) > 0.7:
            break
        angle += sign * 0.08
        yield from ex.move(hold, down_mat(angle), CLOSE, tol=0.01, rot_tol=0.06, max_steps=3, quiet=True)
    ex.say(f"knob {jname} at {ex.joint_now(jname):.2f}")
    yield from ex.gripper(OPEN, steps=8)
    p = ex.p()
    yield from ex.move(p["eef_pos"] + np.array([0, 0, 0.08]), None, OPEN, tol=0.015, max_steps=30)

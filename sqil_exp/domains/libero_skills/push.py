"""Push: slide an object over the table instead of lifting it.

Two uses: plates going to a table region (too wide to pinch, too flat for a rim grasp), and clearing an
object from under where a drawer will open (``clear_of_drawer`` finds the spot, ``push`` slides it there).
"""
from __future__ import annotations

import numpy as np

from .drawer import drawer_joint, handle
from .geometry import CLOSE, MAX_PINCH, TIP_BELOW, closing_angle, down_mat, width_along, wrist_equivalent
from .scene import others, palm_cost, reach


def push_instead(env, priv: dict, src: str, target: str) -> bool:
    """Flat, wide objects (plates) going to a table region are pushed, not lifted."""
    obj = env.privileged(points=True)["objects"][src] if "points" not in priv["objects"][src] \
        else priv["objects"][src]
    P = obj["points"]
    full_w = min(width_along(P[:, :2], a)[0] for a in np.linspace(0, np.pi, 18, endpoint=False))
    height = float(P[:, 2].max() - P[:, 2].min())
    site = priv["sites"].get(target)
    return full_w > MAX_PINCH and height < 0.035 and site is not None and site["parent"] is None


def push(ex, src: str, target):
    """Slide a plate: closed fingers dipped into the plate push its rim from the inside, on the side facing
    the goal (no free space behind the plate needed); the direction is re-aimed at the goal every step."""
    p = ex.pf()
    obj = p["objects"][src]
    P = obj["points"]
    radius = float(np.max(np.linalg.norm(P[:, :2] - obj["pos"][:2], axis=1)))
    inset = radius - 0.024                                 # fingers inside the rim
    zdip = float(P[:, 2].min()) + 0.005 + TIP_BELOW        # fingertips just above the plate's floor
    if isinstance(target, str):
        site = p["sites"][target]
        goal = site["pos"][:2]
        tol = 0.4 * float(np.min(site["size"][:2])) if site["size"] is not None else 0.01
    else:                                   # an xy spot (clearing the way for a drawer)
        goal, tol = np.asarray(target, dtype=float), 0.012
    ex.say(f"push {src} to {target} {np.round(goal, 3)} (tol {tol:.3f})")

    def contact(p):
        c = p["objects"][src]["pos"][:2]
        e = goal - c
        n = np.linalg.norm(e)
        e = e / n if n > 1e-6 else np.array([1.0, 0.0])
        return c + inset * e, e

    # plates slip over the rim; a bowl (cleared from under a drawer) takes it faster, in the 300 steps its
    # task gives for clearing, opening and placing
    speed = 0.35 if float(P[:, 2].max() - P[:, 2].min()) < 0.03 else 0.8
    c0 = obj["pos"][:2]
    _, e = contact(p)
    spot = c0 - 0.01 * e                                   # dip near the centre, then push outwards
    # the palm is 21 cm long: turn it to clear the scene around the plate (prefer across the push)
    Q = others(p, {src})
    cur = closing_angle(p["eef_mat"])
    best = None
    for a in np.linspace(0, np.pi, 12, endpoint=False):
        cost = palm_cost(Q, np.r_[spot, zdip], a) + 0.1 * abs(np.cos(a - np.arctan2(e[1], e[0]) - np.pi / 2))
        if best is None or cost < best[0]:
            best = (cost, a)
    R = down_mat(wrist_equivalent(best[1], cur, float(p["arm_qpos"][6])))
    start = p["eef_pos"]
    high = max(start[2], float(P[:, 2].max()) + 0.08)
    yield from ex.move(np.r_[start[:2], high], None, CLOSE, tol=0.02, max_steps=30, settle=0.02)
    for _ in range(3):      # at most three dips
        p = ex.p()
        c = p["objects"][src]["pos"][:2]
        if np.linalg.norm(goal - c) < tol:
            break
        _, e = contact(p)
        spot = c - 0.01 * e
        yield from ex.move(np.r_[spot, high], R, CLOSE, tol=0.01, max_steps=80)
        yield from ex.move(np.r_[spot, zdip], R, CLOSE, tol=0.006, max_steps=50, speed=0.6)
        for _ in range(120):
            p = ex.p()
            c = p["objects"][src]["pos"][:2]
            if np.linalg.norm(goal - c) < tol:
                break
            if np.linalg.norm(p["eef_pos"][:2] - c) > radius + 0.01:     # slid over the rim: dip again
                ex.say(f"lost the plate at {np.round(c, 3)}; dipping again")
                p = ex.p()
                yield from ex.move(np.r_[p["eef_pos"][:2], high], R, CLOSE, tol=0.02, max_steps=20)
                break
            spot, e = contact(p)
            # keep leading the fingers along e (the arm only pushes while its set-point is ahead), and steer
            # them back onto the line through the plate's centre
            off = p["eef_pos"][:2] - spot
            lateral = off - (off @ e) * e
            target = p["eef_pos"][:2] + 0.04 * e - lateral
            yield ex.servo(p, np.r_[target, zdip - 0.008], R, CLOSE, speed=speed)   # press a little
    ex.say(f"pushed: {src} at {np.round(ex.p()['objects'][src]['pos'][:2], 3)}")
    p = ex.p()
    yield from ex.move(p["eef_pos"] + np.array([0, 0, 0.08]), R, CLOSE, tol=0.015, max_steps=30)


def clear_of_drawer(ex, priv: dict, region: str, src: str, travel: float = 0.15,
                    margin: float = 0.025) -> np.ndarray | None:
    """Where to slide ``src`` so that the drawer of ``region``, once open, does not hang over it (None if it
    is clear already): the nearest free, reachable spot outside the drawer's swept footprint."""
    p = priv if "points" in priv["objects"][src] else ex.pf()
    h, d, jname = handle(p, region)
    d = d[:2] / np.linalg.norm(d[:2])
    _, j = drawer_joint(p, region)
    parent = p["sites"][region]["parent"]
    obj = p["objects"][parent]
    drawer = obj["points"][obj["point_body"] == j["body"]][:, :2]
    n = np.array([-d[1], d[0]])
    da, db = drawer @ d, drawer @ n
    a_lo, a_hi = da.min(), da.max() + travel            # swept by the drawer when opened
    b_lo, b_hi = db.min(), db.max()
    P = p["objects"][src]["points"]
    c = p["objects"][src]["pos"][:2]
    r = float(np.max(np.linalg.norm(P[:, :2] - c, axis=1)))

    def outside(x):
        xa, xb = x @ d, x @ n
        return xa > a_hi + r + margin or xa < a_lo - r - margin or xb > b_hi + r + margin or \
            xb < b_lo - r - margin

    if outside(c):
        return None
    Q = others(p, {src, parent})
    Q = Q[(Q[:, 2] > float(P[:, 2].min()) + 0.004) & (Q[:, 2] < float(P[:, 2].max()) + 0.05)]
    best = None
    for th in np.linspace(-np.pi, np.pi, 24, endpoint=False):
        w = np.array([np.cos(th), np.sin(th)])
        for t in np.arange(0.01, 0.3, 0.01):
            x = c + t * w
            if not outside(x):
                continue
            blocked = (np.linalg.norm(Q[:, :2] - x, axis=1) < r + 0.015).any()
            if not blocked and reach(p, x) < 0.68:
                if best is None or t < best[0]:
                    best = (t, x)
                break
    if best is None:
        return None
    ex.say(f"{src} would be under the open drawer: slide it {best[0]:.2f} m to {np.round(best[1], 3)}")
    return best[1]

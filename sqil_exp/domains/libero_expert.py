"""A scripted LIBERO expert that plans from privileged simulator state (``LiberoEnv.privileged()``).

What it reads: the parsed BDDL goal (``(On bowl_1 plate_1)``, ``(In soup_1 basket_1_contain_region)``,
``(Open cabinet_1_middle_region)``, ``(TurnOn stove_1)``...), the world-frame surface points of every object's
collision geoms (so grasp height, closing direction and clearance come from the real geometry), region sites
and joint positions.  It never reads the instruction text.

How it acts: a sequence of skills (pick-and-place, push, open / close a drawer, turn a knob, put a mug into a
microwave by its handle and swing the door shut) built from the goal
predicates, each a generator of OSC_POSE actions that servo the grip site to way-points computed from the
*current* state every step (so a slipping object or a moving drawer is followed).  Deterministic given the env
state.

Gripper model (Panda in robosuite, measured in the grip-site frame with the hand pointing down): fingers close
along the grip site's x axis, 7.6 cm apart when open; the finger pads span 0.4 cm below to 1.2 cm above the grip
site, the fingertips end 0.9 cm below it and the palm starts 3.1 cm above it (its footprint is about 21 x 7 cm).
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

from .libero import POS_SCALE, ROT_SCALE, LiberoEnv

OPEN, CLOSE = -1.0, 1.0
MAX_PINCH = 0.066          # widest cross-section grasped between the fingers (opening is 0.076)
PALM_ABOVE = 0.031         # palm bottom above the grip site
TIP_BELOW = 0.009          # fingertips below the grip site
PALM_HALF = (0.11, 0.04)   # palm half extents (along the closing axis, across it)
PUSH_TILT = 0.5            # rad: a hand pushing a drawer shut leans its fingertips into the push


# ------------------------------------------------------------------ geometry helpers
def _rot_err(R_des: np.ndarray, R: np.ndarray) -> np.ndarray:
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


def nearest_down(R: np.ndarray) -> np.ndarray:
    """The pointing-down orientation closest to R (after a sideways grasp)."""
    cands = [down_mat(a) for a in np.linspace(-np.pi, np.pi, 72, endpoint=False)]
    return min(cands, key=lambda D: np.linalg.norm(_rot_err(D, R)))


def closing_angle(R: np.ndarray) -> float:
    x = R[:, 0]
    return float(np.arctan2(x[1], x[0]))


def _wrap_pi(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


WRIST_LIMIT = 2.4         # |q7| we let the Panda's last joint reach (its range is +-2.90; the map is not exactly 1:1)


def wrist_equivalent(angle: float, current: float, q7: float, reserve: float = 0.0,
                     dazimuth: tuple[float, ...] = (0.0,)) -> float:
    """The closing angle equivalent to ``angle`` (mod pi: the gripper is symmetric) that the wrist can reach.
    With the hand pointing down, its yaw is about (q1 + q3 + q5) - q7: turning the hand by +d moves the last joint
    by about -d, and carrying it (same yaw) to a place whose azimuth around the robot base differs by +e moves
    the last joint by about +e.  Keep q7 inside its range at every pose to visit (``dazimuth``: their azimuth
    changes from now), also after the further ``reserve`` turn a skill adds (twisting a knob); among those,
    the smallest turn."""
    cands = [current + _wrap_pi(angle - current) + k * np.pi for k in (-2, -1, 0, 1, 2)]

    def worst(c):
        q = [q7 - (c - current) + e for e in dazimuth]
        return max(abs(x) for x in q + [q[-1] - reserve])

    ok = [c for c in cands if worst(c) <= WRIST_LIMIT]
    if ok:
        return min(ok, key=lambda c: abs(c - current))
    return min(cands, key=worst)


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


class Grasp:
    """A planned top-down grasp: grip-site position and closing-axis angle."""

    def __init__(self, pos: np.ndarray, angle: float, kind: str, offset: np.ndarray):
        self.pos, self.angle, self.kind = np.asarray(pos, float), float(angle), kind
        self.offset = offset      # grip position minus object body position at planning time (world frame)

    def __repr__(self):
        return f"Grasp({self.kind}, pos={np.round(self.pos, 3)}, angle={np.degrees(self.angle):.0f}deg)"


# ------------------------------------------------------------------ the expert
class ScriptedExpert:
    """``act(obs) -> action``; call ``reset()`` after every ``env.reset()``."""

    def __init__(self, env: LiberoEnv, verbose: bool = False):
        self.env = env
        self.verbose = verbose
        self.reset()

    # ---------------------------------------------------------------- public API
    def reset(self) -> None:
        self._gen: Iterator[np.ndarray] | None = None
        self._grip = OPEN
        self._prev_pos: np.ndarray | None = None
        self.phase = "start"
        self.log: list[str] = []
        self._spots: dict[tuple[str, str], np.ndarray] = {}

    def act(self, obs=None) -> np.ndarray:
        if self._gen is None:
            self._gen = self._run()
        try:
            a = next(self._gen)
        except StopIteration:
            self._gen = iter(())
            a = self._hold()
        return np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0)

    # ---------------------------------------------------------------- low level
    def _p(self) -> dict:
        """Poses only (cheap, every step)."""
        return self.env.privileged(points=False)

    def _pf(self) -> dict:
        """Poses and point clouds (for planning)."""
        return self.env.privileged(points=True)

    def _say(self, msg: str) -> None:
        self.log.append(f"t={self.env._t} {msg}")
        if self.verbose:
            print(self.log[-1])

    def _servo(self, priv: dict, target: np.ndarray, R_des: np.ndarray | None, grip: float,
               speed: float = 1.0) -> np.ndarray:
        """One OSC_POSE action moving the grip site towards target (and orientation R_des)."""
        pos = priv["eef_pos"]
        vel = np.zeros(3) if self._prev_pos is None else pos - self._prev_pos
        self._prev_pos = pos.copy()
        err = target - pos
        cmd = 1.5 * err - 1.0 * vel                    # set-point step (m); damped against the arm's velocity
        n = np.linalg.norm(cmd)
        lim = 0.05 * speed                             # the largest set-point step, |a| = speed
        if n > lim:
            cmd = cmd * lim / n
        a = np.zeros(7)
        a[:3] = cmd / POS_SCALE
        if R_des is not None:
            r = 1.2 * _rot_err(R_des, priv["eef_mat"])
            rn = np.linalg.norm(r)
            if rn > ROT_SCALE * 0.6:
                r = r * ROT_SCALE * 0.6 / rn
            a[3:6] = r / ROT_SCALE
        a[6] = grip
        self._grip = grip
        return a

    def _hold(self) -> np.ndarray:
        a = np.zeros(7)
        a[6] = self._grip
        return a

    def _move(self, target_fn, R_des_fn=None, grip: float | None = None, tol: float = 0.006,
              rot_tol: float = 0.05, max_steps: int = 80, speed: float = 1.0, settle: float = 0.004,
              quiet: bool = False):
        """Servo until the grip site is within tol of target_fn(priv) (re-evaluated every step)."""
        grip = self._grip if grip is None else grip
        for _ in range(max_steps):
            p = self._p()
            target = np.asarray(target_fn(p) if callable(target_fn) else target_fn, dtype=float)
            R_des = R_des_fn(p) if callable(R_des_fn) else R_des_fn
            pos = p["eef_pos"]
            vel = 0.0 if self._prev_pos is None else np.linalg.norm(pos - self._prev_pos)
            rot_ok = R_des is None or np.linalg.norm(_rot_err(R_des, p["eef_mat"])) < rot_tol
            if np.linalg.norm(target - pos) < tol and rot_ok and vel < settle:
                return True
            yield self._servo(p, target, R_des, grip, speed)
        if not quiet:
            p = self._p()
            self._say(f"move timed out: at {np.round(p['eef_pos'], 3)} target {np.round(target, 3)}")
        return False

    def _gripper(self, grip: float, steps: int = 8):
        """Open or close while holding the current pose."""
        p = self._p()
        target, R = p["eef_pos"].copy(), p["eef_mat"].copy()
        for _ in range(steps):
            yield self._servo(self._p(), target, R, grip)

    # ---------------------------------------------------------------- scene queries
    @staticmethod
    def _others(priv: dict, exclude: set[str]) -> np.ndarray:
        pts = [o["points"] for n, o in priv["objects"].items() if n not in exclude]
        return np.concatenate(pts) if pts else np.zeros((0, 3))

    @staticmethod
    def _ground(priv: dict) -> float:
        return float(min(o["aabb_min"][2] for o in priv["objects"].values() if not o["fixture"]))

    @staticmethod
    def _palm_cost(obstacles: np.ndarray, grip_pos: np.ndarray, angle: float) -> int:
        """Obstacle points the palm (and the wrist above it) would touch with the grip site at grip_pos."""
        z = grip_pos[2]
        return int(in_box(obstacles, grip_pos, angle, (PALM_HALF[0] + 0.006, PALM_HALF[1] + 0.006),
                          z + PALM_ABOVE - 0.004, z + 0.14).sum())

    @staticmethod
    def _finger_room(obstacles: np.ndarray, center: np.ndarray, u: np.ndarray, z: float, start: float) -> float:
        """Free distance along +u from center, beyond ``start``, before an obstacle at finger height."""
        d = obstacles[:, :2] - center[:2]
        v = np.array([-u[1], u[0]])
        along, across = d @ u, d @ v
        m = (np.abs(across) < 0.018) & (along > start) & (obstacles[:, 2] > z - TIP_BELOW - 0.006) & \
            (obstacles[:, 2] < z + PALM_ABOVE)
        return float(along[m].min()) if m.any() else np.inf

    @staticmethod
    def _reach(priv: dict, pos: np.ndarray) -> float:
        return float(np.linalg.norm(pos[:2] - priv["robot_base"][:2]))

    # ---------------------------------------------------------------- grasp planning
    def plan_grasp(self, priv: dict, name: str, place_xy: np.ndarray | None = None,
                   reserve: float = 0.0) -> Grasp:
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
        obstacles = self._others(priv, {name})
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
                room = min(self._finger_room(obstacles, center, s * np.r_[u], gz, 0.0) for s in (1.0, -1.0))
                # a finger landing on something is worse than the palm brushing a neighbour
                bad = 1000 * int(room < 0.069) + self._palm_cost(obstacles, center, a)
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
                room = self._finger_room(obstacles, np.r_[c, gz], u, gz, r)
                rho = min(r - 0.004, room - 0.069)      # outer finger spans rho + [0.038, 0.064]
                if rho < r - 0.03:
                    continue
                g = np.r_[c + rho * u, gz]
                # the inner finger must go into empty space (a bowl, a mug), not onto a closed top
                if self._finger_hits(P, g, a, -1.0):
                    continue
                bad = self._palm_cost(obstacles, g, a)
                turn = abs(wrist_equivalent(a, current, q7, dazimuth=dazs(g)) - current)
                reach = self._reach(priv, g)
                if place_xy is not None:
                    reach = max(reach, self._reach(priv, place_xy + (g[:2] - obj["pos"][:2])))
                # the Panda gets awkward beyond ~0.72 m from its base with the hand pointing down
                # stay off handles and spouts (sides that stick out beyond the typical radius)
                pref = 0.5 * (r - 0.004 - rho) + 0.5 * reach + 3.0 * max(0.0, reach - 0.72) + 0.01 * turn \
                    + 2.0 * abs(r - r_typ)
                cands.append((bad, pref, a, g, "rim"))
        if not cands or min(c[0] for c in cands) > 0:
            # wide and closed (a moka pot): look for any part the fingers can close on, e.g. a handle
            cands += self._sampled_grasps(priv, name, obstacles, current)
        if not cands:      # nothing fits: a centred top-down grasp, the best we can do
            c = np.r_[(P[:, :2].max(0) + P[:, :2].min(0)) / 2, max(bottom + 0.013, top - 0.022)]
            cands.append((9999, 0.0, current, c, "fallback"))
        cands.sort(key=lambda c: (c[0], c[1]))
        bad, _, a, g, kind = cands[0]
        return Grasp(g, wrist_equivalent(a, current, q7, reserve, dazs(g)), kind + ("?" if bad else ""),
                     g - obj["pos"])

    def _escape_overhang(self, priv: dict, name: str) -> np.ndarray | None:
        """Horizontal shift that moves the object's footprint out from under obstacles above it (a cabinet top
        over an open drawer), limited by the free room around the object; None if nothing overhangs."""
        obj = priv["objects"][name]
        P = obj["points"]
        c = (P[:, :2].max(0) + P[:, :2].min(0)) / 2
        radius = float(np.max(np.linalg.norm(P[:, :2] - c, axis=1)))
        Q = self._others(priv, {name})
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

    @staticmethod
    def _finger_hits(points: np.ndarray, grip: np.ndarray, angle: float, side: float) -> bool:
        """Would the open finger on ``side`` (+1 / -1 along the closing axis) overlap any of points?"""
        u = np.array([np.cos(angle), np.sin(angle)])
        center = grip[:2] + side * 0.051 * u
        return bool(in_box(points, center, angle, (0.014, 0.012), grip[2] - TIP_BELOW - 0.003,
                           grip[2] + PALM_ABOVE).any())

    def _sampled_grasps(self, priv: dict, name: str, obstacles: np.ndarray, current: float) -> list:
        q7 = float(priv["arm_qpos"][6])
        """Top-down pinches sampled over the object's footprint: the pads must close on a narrow part of the
        object (at most MAX_PINCH wide), the open fingers and the palm must touch nothing; as deep as the
        palm allows.  Finds handles of pots and similar parts a whole-object grasp cannot take."""
        obj = priv["objects"][name]
        P = self.env.object_points(name.split("::")[0]) if "::" not in name else obj["points"]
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
                    if self._finger_hits(allpts, g, a, 1.0) or self._finger_hits(allpts, g, a, -1.0):
                        continue
                    offc = abs(span.max() + span.min()) / 2       # material off-centre: pushed when closing
                    dist = float(np.linalg.norm(xy - obj["pos"][:2]))
                    turn = abs(wrist_equivalent(a, current, q7) - current)
                    # thin parts (handles) are held firmly; a wide strip near the opening is not
                    width = float(span.max() - span.min())
                    out.append((0, offc + width + 0.2 * dist + 0.01 * turn, a,
                                np.r_[xy + u * (span.max() + span.min()) / 2, gz], "part"))
        return out

    # ---------------------------------------------------------------- heights
    def _path_height(self, priv: dict, start: np.ndarray, goal: np.ndarray, exclude: set[str],
                     half_width: float) -> float:
        """Highest obstacle point within half_width of the xy segment start -> goal."""
        Q = self._others(priv, exclude)
        if not len(Q):
            return self._ground(priv)
        s, g = start[:2], goal[:2]
        d = g - s
        L = float(np.linalg.norm(d))
        rel = Q[:, :2] - s
        if L < 1e-6:
            dist = np.linalg.norm(rel, axis=1)
        else:
            t = np.clip(rel @ d / L ** 2, 0.0, 1.0)
            dist = np.linalg.norm(rel - t[:, None] * d, axis=1)
        near = Q[dist < half_width]
        return float(near[:, 2].max()) if len(near) else self._ground(priv)

    # ---------------------------------------------------------------- skills
    def _run(self):
        priv = self._pf()
        plan = self._make_plan(priv)
        self._say(f"plan {plan}")
        for skill, args in plan:
            self.phase = skill
            try:
                yield from getattr(self, f"_skill_{skill}")(*args)
            except Exception as e:  # noqa: BLE001 - a skill that cannot cope ends the attempt, not the episode
                self._say(f"skill {skill}{args} failed: {type(e).__name__}: {e}")
                break
        self.phase = "done"
        # hold position until the episode ends
        while True:
            yield self._hold()

    def _make_plan(self, priv: dict) -> list[tuple[str, tuple]]:
        """Skills from the BDDL goal: open / turn on first, then pick-and-place (or push, or insert into an
        enclosure with a hinged door), close last. Not scripted (``NotImplementedError`` naming the predicate):
        opening a hinged door."""
        first, middle, last = [], [], []
        for pred in priv["goal"]:
            kind = pred[0].lower()
            if kind == "in" and self._door(priv, (priv["sites"].get(pred[2]) or {}).get("parent")):
                middle.append(("insert", (pred[1], pred[2])))     # into an enclosure with a hinged door
            elif kind in ("on", "in"):
                src, target = pred[1], pred[2]
                drawer = self._drawer_joint(priv, target)
                if drawer is not None and not self._is_open(priv, target) and ("open", (target,)) not in first:
                    # put something into a closed drawer: open it, after sliding the object out of the way if
                    # the opened drawer would hang over it
                    spot = self._clear_of_drawer(priv, target, src)
                    if spot is not None:
                        first.append(("push", (src, spot)))
                    first.append(("open", (target,)))
                if self._push_instead(priv, src, target):
                    middle.append(("push", (src, target)))
                else:
                    middle.append(("pick_place", (src, target, kind)))
            elif kind == "close" and self._door(priv, pred[1]):
                last.append(("close_door", (pred[1],)))
            elif kind == "open" and self._door(priv, pred[1]):
                raise NotImplementedError(f"goal predicate {pred} is not scripted: opening a hinged door")
            elif kind in ("open", "close"):
                (first if kind == "open" else last).append((kind, (pred[1],)))
            elif kind == "turnon":
                first.append(("turn_on", (pred[1],)))
            else:
                raise NotImplementedError(f"goal predicate {pred} is not scripted")
        self._share_sites(priv, middle)
        return first + middle + last

    @staticmethod
    def _support_and_overhang(zs: np.ndarray, height: float) -> tuple[float, float]:
        """Given the heights of everything over an object's footprint, the surface it would rest on (the top of
        the lowest layer) and the underside of whatever hangs over it (inf if nothing)."""
        if not len(zs):
            return -np.inf, np.inf
        zs = np.sort(zs)
        gaps = np.nonzero(np.diff(zs) > height + 0.008)[0]
        if not len(gaps):
            return float(zs[-1]), np.inf
        return float(zs[gaps[0]]), float(zs[gaps[0] + 1])

    def _free_spot(self, priv: dict, src: str, site: str) -> np.ndarray:
        """Where in a region site to put src's body: a spot (inside the inner 70 % of the site) on the lowest
        support -- the drawer floor, not the drawer's front panel -- preferring nothing overhead, then the centre."""
        s = priv["sites"][site]
        if s["size"] is None:
            return s["pos"][:2].copy()
        half = np.abs(s["mat"] @ s["size"])[:2] * 0.7
        obj = priv["objects"][src]
        foot = obj["points"][:, :2] - obj["pos"][:2]
        height = float(np.ptp(obj["points"][:, 2]))
        Q = self._others(priv, {src})
        best = None
        for dx in np.linspace(-half[0], half[0], 9):
            for dy in np.linspace(-half[1], half[1], 9):
                xy = s["pos"][:2] + np.array([dx, dy])
                support, over = self._support_and_overhang(Q[self._under(Q, foot + xy), 2], height)
                cost = (round(support, 2), over < np.inf, float(np.hypot(dx, dy)))
                if best is None or cost < best[0]:
                    best = (cost, xy)
        return best[1]

    @staticmethod
    def _under(Q: np.ndarray, foot_xy: np.ndarray, cell: float = 0.012) -> np.ndarray:
        """Mask of points Q lying over the footprint (xy points) of an object, on a cell grid."""
        key = lambda xy: np.floor(xy[:, 0] / cell).astype(np.int64) * 1_000_003 + np.floor(xy[:, 1] / cell).astype(np.int64)
        return np.isin(key(Q[:, :2]), np.unique(key(foot_xy)))

    def _share_sites(self, priv: dict, steps: list) -> None:
        """Several objects going *on* one region site (two moka pots on a stove): give each its own spot, spread
        across the site along the world axis (x or y) that keeps their footprints (as they will be carried,
        top-down without turning) farthest apart."""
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
                self._spots[(src, site)] = off

    # ---------------------------------------------------------------- articulated objects
    @staticmethod
    def _drawer_joint(priv: dict, region: str) -> tuple[str, dict] | None:
        """The slide / hinge joint that moves a region site (a drawer, a door), if any."""
        site = priv["sites"].get(region)
        if site and site["joints"]:
            return next(iter(site["joints"].items()))
        obj = priv["objects"].get(region)
        if obj and obj["joints"]:
            return next(iter(obj["joints"].items()))
        return None

    def _is_open(self, priv: dict, region: str) -> bool:
        name, j = self._drawer_joint(priv, region)
        obj = self.env.inner.get_object(priv["sites"][region]["parent"] if region in priv["sites"] else region)
        return bool(obj.is_open(j["qpos"]))

    def _is_closed(self, priv: dict, region: str) -> bool:
        name, j = self._drawer_joint(priv, region)
        obj = self.env.inner.get_object(priv["sites"][region]["parent"] if region in priv["sites"] else region)
        return bool(obj.is_close(j["qpos"]))

    def _joint_now(self, jname: str) -> float:
        sim = self.env.inner.sim
        return float(sim.data.qpos[sim.model.get_joint_qpos_addr(jname)])

    def _handle(self, priv: dict, region: str) -> tuple[np.ndarray, np.ndarray, str]:
        """(handle centre, opening direction (unit, horizontal), joint name) of a drawer."""
        handle, d, jname = self._handle_points(priv, region)
        return (handle.max(0) + handle.min(0)) / 2, d, jname

    def _handle_reach(self, priv: dict, region: str, side: np.ndarray, finger: float = 0.012) -> float:
        """How far from the handle's centre, along the horizontal unit vector ``side``, closed fingers still
        push on the handle (its half-length less a finger's half-width; 0 for a knob)."""
        handle, _, _ = self._handle_points(priv, region)
        along = handle @ side
        return max(0.0, (along.max() - along.min()) / 2 - finger)

    def _handle_points(self, priv: dict, region: str) -> tuple[np.ndarray, np.ndarray, str]:
        """(surface points of a drawer's handle -- the front 1.8 cm of the drawer --, opening direction, joint)."""
        jname, j = self._drawer_joint(priv, region)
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

    def _clear_of_drawer(self, priv: dict, region: str, src: str, travel: float = 0.15,
                         margin: float = 0.025) -> np.ndarray | None:
        """Where to slide ``src`` so that the drawer of ``region``, once open, does not hang over it (None if it
        is clear already): the nearest free, reachable spot outside the drawer's swept footprint."""
        p = priv if "points" in priv["objects"][src] else self._pf()
        h, d, jname = self._handle(p, region)
        d = d[:2] / np.linalg.norm(d[:2])
        _, j = self._drawer_joint(p, region)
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
        Q = self._others(p, {src, parent})
        Q = Q[(Q[:, 2] > float(P[:, 2].min()) + 0.004) & (Q[:, 2] < float(P[:, 2].max()) + 0.05)]
        best = None
        for th in np.linspace(-np.pi, np.pi, 24, endpoint=False):
            w = np.array([np.cos(th), np.sin(th)])
            for t in np.arange(0.01, 0.3, 0.01):
                x = c + t * w
                if not outside(x):
                    continue
                blocked = (np.linalg.norm(Q[:, :2] - x, axis=1) < r + 0.015).any()
                if not blocked and self._reach(p, x) < 0.68:
                    if best is None or t < best[0]:
                        best = (t, x)
                    break
        if best is None:
            return None
        self._say(f"{src} would be under the open drawer: slide it {best[0]:.2f} m to {np.round(best[1], 3)}")
        return best[1]

    def _horizontal_mat(self, approach: np.ndarray, current: np.ndarray, flat: bool = False) -> np.ndarray:
        """Hand pointing along ``approach`` (horizontal), fingers closing vertically -- or, ``flat``, sideways, the
        palm then standing only 4 cm above and below the grip site; the closer of the two such orientations."""
        z = approach / np.linalg.norm(approach)
        side = np.cross(z, [0.0, 0.0, 1.0]) if flat else np.array([0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        best = None
        for x in (side, -side):
            R = np.column_stack([x, np.cross(z, x), z])
            e = np.linalg.norm(_rot_err(R, current))
            if best is None or e < best[0]:
                best = (e, R)
        return best[1]

    def _skill_open(self, region: str):
        p = self._pf()
        if self._is_open(p, region):
            return
        h, d, jname = self._handle(p, region)
        R = self._horizontal_mat(-d, p["eef_mat"])
        self._say(f"open {region}: handle {np.round(h, 3)} pull along {np.round(d, 2)}")
        start = p["eef_pos"]
        pre = h + 0.10 * d
        yield from self._move(np.r_[start[:2], max(start[2], h[2] + 0.12)], None, OPEN, tol=0.02, max_steps=30,
                              settle=0.02)
        yield from self._move(pre + np.array([0, 0, 0.03]), R, OPEN, tol=0.015, rot_tol=0.08, max_steps=80,
                              settle=0.015)
        yield from self._move(h + 0.004 * d, R, OPEN, tol=0.005, max_steps=50, speed=0.7, settle=0.005)
        yield from self._gripper(CLOSE, steps=8)
        # pull until the drawer counts as open (with a little margin)
        for _ in range(80):
            p = self._p()
            if self._is_open(p, region) and abs(self._joint_now(jname)) > 0.152:
                break
            yield self._servo(p, p["eef_pos"] + 0.04 * d, R, CLOSE, speed=0.8)
        self._say(f"drawer {jname} at {self._joint_now(jname):.3f}")
        yield from self._gripper(OPEN, steps=8)
        p = self._p()
        # back off and up; the next skill turns the hand down again on its way
        yield from self._move(p["eef_pos"] + 0.06 * d + np.array([0, 0, 0.04]), R, OPEN, tol=0.015, max_steps=30,
                              settle=0.03)

    def _skill_close(self, region: str):
        p = self._pf()
        if self._is_closed(p, region):
            return
        h, d, jname = self._handle(p, region)
        # push the handle with the closed fingers, the hand pointing down and leaning in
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
        contact = h + 0.03 * d + self._handle_reach(p, region, side) * side
        self._say(f"close {region}: push at {np.round(contact, 3)} along {np.round(-d, 2)}")
        start = p["eef_pos"]
        high = max(start[2], h[2] + 0.10)
        yield from self._move(np.r_[start[:2], high], None, CLOSE, tol=0.02, max_steps=30, settle=0.02)
        yield from self._move(np.r_[contact[:2] + 0.03 * d[:2], high], R, CLOSE, tol=0.01, max_steps=80)
        yield from self._move(np.r_[contact[:2] + 0.03 * d[:2], h[2]], R, CLOSE, tol=0.006, max_steps=50,
                              speed=0.6)
        for _ in range(120):
            p = self._p()
            if self._is_closed(p, region) and self._joint_now(jname) > 0.002:
                break
            # the drawer is heavily damped: keep the set-point well ahead so the arm pushes hard enough
            yield self._servo(p, np.r_[p["eef_pos"][:2] - 0.06 * d[:2], h[2]], R, CLOSE, speed=1.0)
        self._say(f"drawer {jname} at {self._joint_now(jname):.3f}")
        p = self._p()
        yield from self._move(p["eef_pos"] + np.r_[0.04 * d[:2], 0.08], R, CLOSE, tol=0.015, max_steps=30)

    # ---------------------------------------------------------------- enclosures with a hinged door
    @staticmethod
    def _door(priv: dict, name: str | None) -> tuple[str, dict] | None:
        """The hinge joint of an object's door (the microwave's), if it has one: a hinged part reaching over
        10 cm from its axis (a stove's knob is hinged too, and smaller)."""
        obj = priv["objects"].get(name) or {}
        for k, j in obj.get("joints", {}).items():
            part = obj["points"][obj["point_body"] == j["body"]][:, :2] - j["anchor"][:2]
            if j["type"] == "hinge" and len(part) and np.linalg.norm(part, axis=1).max() > 0.10:
                return k, j
        return None

    def _opening(self, priv: dict, region: str) -> tuple[np.ndarray, float]:
        """(unit horizontal vector ``out`` through the open side of the enclosure holding ``region``, and where its
        front face is along ``out``): of the four ways out of the region's centre, the one with no wall in it."""
        s = priv["sites"][region]
        parent = priv["objects"][s["parent"]]
        _, door = self._door(priv, s["parent"])
        walls = parent["points"][parent["point_body"] != door["body"]]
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

    def _skill_insert(self, src: str, region: str):
        """Put a mug into an enclosure through its side opening (the microwave). The hand, horizontal and pointing
        in, pinches the handle's outer bar, so only the fingers go in and the palm stays below the enclosure's
        top; the mug goes in until its handle is 2 cm inside the front (clear of the door), and is set down."""
        p = self._pf()
        out, front = self._opening(p, region)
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
        R = self._horizontal_mat(-out, p["eef_mat"], flat=True)
        s = p["sites"][region]
        goal_axis = s["pos"][:2] - (s["pos"][:2] @ out[:2]) * out[:2] + (front - 0.02 - reach) * out[:2]
        walls = p["objects"][s["parent"]]["points"]
        under = walls[(np.linalg.norm(walls[:, :2] - goal_axis, axis=1) < r) & (walls[:, 2] < s["pos"][2])]
        lift = float(under[:, 2].max()) + 0.02 - float(P[:, 2].min())   # mug bottom 2 cm over the floor inside
        self._say(f"insert {src} into {region} (open towards {out[:2]}): handle bar {np.round(grip, 3)}, "
                  f"mug axis to {np.round(goal_axis, 3)}, lift {lift:.3f}")
        start = p["eef_pos"]
        high = max(start[2], float(P[:, 2].max()) + 0.1)
        behind = grip + 0.10 * out
        yield from self._move(np.r_[start[:2], high], None, OPEN, tol=0.02, max_steps=30, settle=0.02)
        yield from self._move(np.r_[behind[:2], high], R, OPEN, tol=0.015, rot_tol=0.08, max_steps=80, settle=0.015)
        yield from self._move(behind, R, OPEN, tol=0.008, max_steps=50, settle=0.01)
        yield from self._move(lambda q: q["objects"][src]["pos"] + (grip - obj["pos"]), R, OPEN, tol=0.004,
                              max_steps=50, speed=0.5, settle=0.003)
        yield from self._gripper(CLOSE, steps=10)
        q = self._p()
        yield from self._move(q["eef_pos"] + np.r_[0, 0, lift], R, CLOSE, tol=0.008, max_steps=40, settle=0.01)
        q = self._p()
        goal = q["eef_pos"] + np.r_[goal_axis - axis_xy, 0.0]     # the grip goes where the mug's axis goes
        yield from self._move(goal + 0.12 * out, R, CLOSE, tol=0.01, max_steps=80, settle=0.015)
        yield from self._move(goal, R, CLOSE, tol=0.006, max_steps=80, speed=0.5, settle=0.005)
        yield from self._move(goal - np.r_[0, 0, lift - 0.008], R, CLOSE, tol=0.005, max_steps=30, speed=0.4,
                              settle=0.004)
        yield from self._gripper(OPEN, steps=8)
        q = self._p()
        self._say(f"set {src} down at {np.round(q['objects'][src]['pos'], 3)}")
        yield from self._move(q["eef_pos"] + 0.14 * out, R, OPEN, tol=0.015, max_steps=40, settle=0.03)

    def _skill_close_door(self, name: str):
        """Swing a hinged door shut: the hand, pointing down with closed fingers and its narrow side to the door,
        pushes the door's outer face three quarters of the way out from the hinge, along the arc (re-aimed
        and turned with the door every step) until the door is shut."""
        p = self._pf()
        jname, j = self._door(p, name)
        obj = self.env.inner.get_object(name)
        if obj.is_close(self._joint_now(jname)):
            return
        lo, hi = j["range"]
        closed = hi if abs(hi) < abs(lo) else lo
        door = p["objects"][name]["points"][p["objects"][name]["point_body"] == j["body"]]
        anchor, q0, up = j["anchor"][:2], j["qpos"], float(np.sign(j["axis"][2]))
        arm = door[:, :2] - anchor
        e0 = arm.mean(0) / np.linalg.norm(arm.mean(0))
        rho = 0.75 * float(np.max(np.linalg.norm(arm, axis=1)))
        z, top = float(door[:, 2].min()) + 0.05, float(door[:, 2].max())
        spin = float(np.sign(closed - q0)) * up             # +1: the door shuts turning counter-clockwise

        def frame(qpos: float) -> tuple[np.ndarray, np.ndarray]:
            """(unit direction hinge -> door, unit direction the door's face moves in as it shuts)."""
            th = (qpos - q0) * up
            e = np.array([np.cos(th) * e0[0] - np.sin(th) * e0[1], np.sin(th) * e0[0] + np.cos(th) * e0[1]])
            return e, spin * np.array([-e[1], e[0]])

        def hand(q):
            e, _ = frame(self._joint_now(jname))
            return down_mat(wrist_equivalent(float(np.arctan2(e[1], e[0])), closing_angle(q["eef_mat"]),
                                             float(q["arm_qpos"][6])))

        def behind(q):
            e, t = frame(self._joint_now(jname))
            return np.r_[anchor + rho * e - 0.06 * t, z]

        self._say(f"close {name}: push its door {rho:.2f} m out from the hinge, along the arc")
        start = p["eef_pos"]
        high = max(start[2], top + 0.06)
        yield from self._move(np.r_[start[:2], high], None, CLOSE, tol=0.02, max_steps=30, settle=0.02)
        yield from self._move(lambda q: np.r_[behind(q)[:2], high], hand, CLOSE, tol=0.012, rot_tol=0.1,
                              max_steps=80, settle=0.015)
        yield from self._move(behind, hand, CLOSE, tol=0.008, max_steps=50, settle=0.01)
        for _ in range(200):
            q = self._p()
            now = self._joint_now(jname)
            if obj.is_close(now):
                break
            e, t = frame(now)
            yield self._servo(q, np.r_[anchor + rho * e + 0.05 * t, z], hand(q), CLOSE, speed=0.8)
        self._say(f"door {jname} at {self._joint_now(jname):.3f}")
        q = self._p()
        _, t = frame(self._joint_now(jname))
        yield from self._move(q["eef_pos"] + np.r_[-0.06 * t, 0.06], None, CLOSE, tol=0.015, max_steps=30)

    def _skill_turn_on(self, name: str):
        """Twist a knob about its hinge: pinch it, turn the wrist, let go."""
        p = self._pf()
        jname, j = next((k, v) for k, v in p["objects"][name]["joints"].items() if v["type"] == "hinge")
        obj = self.env.inner.get_object(name)
        pts, body = p["objects"][name]["points"], p["objects"][name]["point_body"]
        knob = pts[body == j["body"]]
        grip = knob[:, 2] > knob[:, 2].max() - 0.03          # the raised grip bar on top of the dial
        # plan a pinch of the grip bar, everything else (the dial ring, the stove) being an obstacle
        view = {**p, "objects": {**{k: v for k, v in p["objects"].items() if k != name},
                                 name + "::knob": {**p["objects"][name], "points": knob[grip]},
                                 name + "::rest": {**p["objects"][name], "points": np.concatenate(
                                     [pts[body != j["body"]], knob[~grip]])}}}
        sign = 1.0 if j["axis"][2] > 0 else -1.0      # +qpos turns counter-clockwise about +z
        g = self.plan_grasp(view, name + "::knob", reserve=sign * 1.0)
        self._say(f"turn on {name}: {g}, axis {np.round(j['axis'], 2)}")
        R = down_mat(g.angle)
        start = p["eef_pos"]
        high = max(start[2], g.pos[2] + 0.10)
        yield from self._move(np.r_[start[:2], high], None, OPEN, tol=0.02, max_steps=30, settle=0.02)
        yield from self._move(np.r_[g.pos[:2], high], R, OPEN, tol=0.01, max_steps=80)
        yield from self._move(g.pos, R, OPEN, tol=0.004, max_steps=50, speed=0.6, settle=0.003)
        yield from self._gripper(CLOSE, steps=10)
        hold = self._p()["eef_pos"].copy()
        angle = g.angle
        for _ in range(60):
            if obj.turn_on(self._joint_now(jname)) and self._joint_now(jname) > 0.7:
                break
            angle += sign * 0.08
            yield from self._move(hold, down_mat(angle), CLOSE, tol=0.01, rot_tol=0.06, max_steps=3, quiet=True)
        self._say(f"knob {jname} at {self._joint_now(jname):.2f}")
        yield from self._gripper(OPEN, steps=8)
        p = self._p()
        yield from self._move(p["eef_pos"] + np.array([0, 0, 0.08]), None, OPEN, tol=0.015, max_steps=30)

    # ---------------------------------------------------------------- pushing (plates)
    def _push_instead(self, priv: dict, src: str, target: str) -> bool:
        """Flat, wide objects (plates) going to a table region are pushed, not lifted."""
        obj = self.env.privileged(points=True)["objects"][src] if "points" not in priv["objects"][src] \
            else priv["objects"][src]
        P = obj["points"]
        full_w = min(width_along(P[:, :2], a)[0] for a in np.linspace(0, np.pi, 18, endpoint=False))
        height = float(P[:, 2].max() - P[:, 2].min())
        site = priv["sites"].get(target)
        return full_w > MAX_PINCH and height < 0.035 and site is not None and site["parent"] is None

    def _skill_push(self, src: str, target):
        """Slide a plate: closed fingers dipped into the plate push its rim from the inside, on the side facing
        the goal (no free space behind the plate needed); the direction is re-aimed at the goal every step."""
        p = self._pf()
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
        self._say(f"push {src} to {target} {np.round(goal, 3)} (tol {tol:.3f})")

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
        Q = self._others(p, {src})
        cur = closing_angle(p["eef_mat"])
        best = None
        for a in np.linspace(0, np.pi, 12, endpoint=False):
            cost = self._palm_cost(Q, np.r_[spot, zdip], a) + 0.1 * abs(np.cos(a - np.arctan2(e[1], e[0]) - np.pi / 2))
            if best is None or cost < best[0]:
                best = (cost, a)
        R = down_mat(wrist_equivalent(best[1], cur, float(p["arm_qpos"][6])))
        start = p["eef_pos"]
        high = max(start[2], float(P[:, 2].max()) + 0.08)
        yield from self._move(np.r_[start[:2], high], None, CLOSE, tol=0.02, max_steps=30, settle=0.02)
        for dip in range(3):
            p = self._p()
            c = p["objects"][src]["pos"][:2]
            if np.linalg.norm(goal - c) < tol:
                break
            _, e = contact(p)
            spot = c - 0.01 * e
            yield from self._move(np.r_[spot, high], R, CLOSE, tol=0.01, max_steps=80)
            yield from self._move(np.r_[spot, zdip], R, CLOSE, tol=0.006, max_steps=50, speed=0.6)
            for _ in range(120):
                p = self._p()
                c = p["objects"][src]["pos"][:2]
                if np.linalg.norm(goal - c) < tol:
                    break
                if np.linalg.norm(p["eef_pos"][:2] - c) > radius + 0.01:     # slid over the rim: dip again
                    self._say(f"lost the plate at {np.round(c, 3)}; dipping again")
                    p = self._p()
                    yield from self._move(np.r_[p["eef_pos"][:2], high], R, CLOSE, tol=0.02, max_steps=20)
                    break
                spot, e = contact(p)
                # keep leading the fingers along e (the arm only pushes while its set-point is ahead), and steer
                # them back onto the line through the plate's centre
                off = p["eef_pos"][:2] - spot
                lateral = off - (off @ e) * e
                target = p["eef_pos"][:2] + 0.04 * e - lateral
                yield self._servo(p, np.r_[target, zdip - 0.008], R, CLOSE, speed=speed)   # press a little
        self._say(f"pushed: {src} at {np.round(self._p()['objects'][src]['pos'][:2], 3)}")
        p = self._p()
        yield from self._move(p["eef_pos"] + np.array([0, 0, 0.08]), R, CLOSE, tol=0.015, max_steps=30)

    def _target_xy(self, priv: dict, target: str, src: str | None = None) -> np.ndarray:
        """Where src's body goes: the target object's / site's centre, plus src's share of a crowded site."""
        if target in priv["objects"]:
            xy = priv["objects"][target]["pos"][:2].copy()
        else:
            xy = priv["sites"][target]["pos"][:2].copy()
        return xy + self._spots.get((src, target), 0.0)

    def _skill_pick_place(self, src: str, target: str, relation: str):
        for attempt in range(3):
            ok = yield from self._pick(src, target)
            if ok:
                break
            self._say(f"grasp of {src} failed (attempt {attempt + 1})")
        else:
            return
        yield from self._place(src, target, relation)

    def _pick(self, src: str, target: str | None = None):
        priv = self._pf()
        g = self.plan_grasp(priv, src, None if target is None else self._target_xy(priv, target, src))
        self._say(f"pick {src}: {g}")
        R = down_mat(g.angle)
        obj0 = priv["objects"][src]
        top = float(obj0["aabb_max"][2])
        start = priv["eef_pos"]
        # cruise over everything between here and the object, palm clear of it
        cruise = self._path_height(priv, start, g.pos, {src}, PALM_HALF[0]) + 0.04 - TIP_BELOW
        cruise = max(cruise, top + 0.06, g.pos[2] + 0.08)
        if start[2] < cruise - 0.02:
            yield from self._move(np.r_[start[:2], cruise], None, OPEN, tol=0.03, max_steps=40, settle=0.05)
        yield from self._move(lambda p: np.r_[p["objects"][src]["pos"][:2] + g.offset[:2], cruise], R, OPEN,
                              tol=0.012, rot_tol=0.25, max_steps=100, settle=0.015)
        # descend on the (tracked) grasp point
        yield from self._move(lambda p: p["objects"][src]["pos"] + g.offset, R, OPEN, tol=0.004,
                              max_steps=60, speed=0.6, settle=0.003)
        p = self._p()
        self._say(f"at grasp: eef {np.round(p['eef_pos'], 3)} want {np.round(p['objects'][src]['pos'] + g.offset, 3)} "
                  f"obj {np.round(p['objects'][src]['pos'], 3)}")
        yield from self._gripper(CLOSE, steps=10)
        p = self._p()
        self._say(f"closed: fingers {np.round(p['gripper_qpos'], 4)} obj {np.round(p['objects'][src]['pos'], 3)}")
        # anything overhanging the object (a cabinet top over a drawer)? slide out from under it first
        p = self._pf()
        shift = self._escape_overhang(p, src)
        if shift is not None:
            self._say(f"sliding {np.round(shift, 3)} out from under an overhang")
            yield from self._move(p["eef_pos"] + shift, R, CLOSE, tol=0.004, max_steps=30, speed=0.4)
        # lift a little and check the object comes along
        z0 = float(self._p()["objects"][src]["pos"][2])
        p = self._p()
        lift = p["eef_pos"] + np.array([0, 0, 0.06])
        yield from self._move(lift, R, CLOSE, tol=0.015, max_steps=30, settle=0.03)
        p = self._p()
        fingers = float(np.sum(np.abs(p["gripper_qpos"])))
        held = p["objects"][src]["pos"][2] - z0 > 0.025 and fingers > 0.003
        self._say(f"lifted: eef {np.round(p['eef_pos'], 3)} object rose {p['objects'][src]['pos'][2] - z0:.3f} "
                  f"fingers {fingers:.4f}")
        if not held:
            yield from self._gripper(OPEN, steps=8)
            p = self._p()
            yield from self._move(p["eef_pos"] + np.array([0, 0, 0.05]), R, OPEN, tol=0.01, max_steps=20)
        return held

    def _place(self, src: str, target: str, relation: str):
        priv = self._pf()
        R = priv["eef_mat"].copy()
        angle = closing_angle(R)
        obj = priv["objects"][src]
        hang = float(priv["eef_pos"][2] - obj["aabb_min"][2])       # object bottom below the grip site
        radius = float(np.max(np.linalg.norm(obj["points"][:, :2] - obj["pos"][:2], axis=1)))
        if target in priv["sites"] and (src, target) not in self._spots:
            self._spots[(src, target)] = self._free_spot(priv, src, target) - priv["sites"][target]["pos"][:2]
        goal_xy = self._target_xy(priv, target, src)
        # cruise: object bottom and palm above everything on the way
        path_top = self._path_height(priv, priv["eef_pos"], np.r_[goal_xy, 0], {src}, max(radius, PALM_HALF[0]))
        cruise = max(path_top + 0.03 + hang, priv["eef_pos"][2])
        self._say(f"place {src} {relation} {target}: hang={hang:.3f} cruise={cruise:.3f}")

        def above(p):
            o = p["objects"][src]
            return np.r_[p["eef_pos"][:2] + (self._target_xy(p, target, src) - o["pos"][:2]), cruise]

        if priv["eef_pos"][2] < cruise - 0.03:
            yield from self._move(np.r_[priv["eef_pos"][:2], cruise], R, CLOSE, tol=0.03, max_steps=40, settle=0.05)
        yield from self._move(above, R, CLOSE, tol=0.012, max_steps=80, settle=0.01)
        # release height: object bottom just above the support under it, palm and fingers above the rest
        p = self._pf()
        Q = self._others(p, {src})
        foot = Q[self._under(Q, p["objects"][src]["points"][:, :2] + (goal_xy - p["objects"][src]["pos"][:2]))]
        support, overhang = self._support_and_overhang(foot[:, 2], float(np.ptp(p["objects"][src]["points"][:, 2])))
        support = support if len(foot) else self._ground(p)
        eef_goal = p["eef_pos"][:2] + (goal_xy - p["objects"][src]["pos"][:2])
        palm = Q[in_box(Q, eef_goal, angle, PALM_HALF, -np.inf, np.inf)]
        palm_top = float(palm[:, 2].max()) if len(palm) else self._ground(p)
        release = max(support + 0.012 + hang, palm_top + 0.012 - PALM_ABOVE)
        self._say(f"release at z={release:.3f} (support {support:.3f}, palm obstacles {palm_top:.3f})")

        def down(p):
            o = p["objects"][src]
            return np.r_[p["eef_pos"][:2] + (self._target_xy(p, target, src) - o["pos"][:2]), release]

        yield from self._move(down, R, CLOSE, tol=0.005, max_steps=80, speed=0.6, settle=0.003)
        yield from self._gripper(OPEN, steps=8)
        p = self._p()
        yield from self._move(p["eef_pos"] + np.array([0, 0, 0.08]), R, OPEN, tol=0.02, max_steps=30, settle=0.05)

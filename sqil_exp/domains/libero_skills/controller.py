"""The OSC_POSE servo every skill is built from: way-points in, one action per step out.

A skill is a generator of actions; it moves with ``yield from ex.move(...)`` (re-evaluating its target from
the *current* simulator state every step, so a slipping object or a moving drawer is followed) and
``ex.gripper(...)``.  The controller also keeps the expert's log, which the tests and the expert's
record read.
"""
from __future__ import annotations

import numpy as np

from ..libero import POS_SCALE, ROT_SCALE, LiberoEnv
from .geometry import rot_err


class Controller:
    """Servoing of the grip site on a ``LiberoEnv``; its state (``_grip``, ``_prev_pos``, ``log``) is set by the
    expert's ``reset()``."""

    def __init__(self, env: LiberoEnv, verbose: bool = False):
        self.env = env
        self.verbose = verbose

    def p(self) -> dict:
        """Poses only (cheap, every step)."""
        return self.env.privileged(points=False)

    def pf(self) -> dict:
        """Poses and point clouds (for planning)."""
        return self.env.privileged(points=True)

    def say(self, msg: str) -> None:
        self.log.append(f"t={self.env._t} {msg}")
        if self.verbose:
            print(self.log[-1])

    def joint_now(self, jname: str) -> float:
        """A joint's position right now (drawers, doors and knobs move while a skill pushes them)."""
        sim = self.env.inner.sim
        return float(sim.data.qpos[sim.model.get_joint_qpos_addr(jname)])

    def servo(self, priv: dict, target: np.ndarray, R_des: np.ndarray | None, grip: float,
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
            r = 1.2 * rot_err(R_des, priv["eef_mat"])
            rn = np.linalg.norm(r)
            if rn > ROT_SCALE * 0.6:
                r = r * ROT_SCALE * 0.6 / rn
            a[3:6] = r / ROT_SCALE
        a[6] = grip
        self._grip = grip
        return a

    def hold(self) -> np.ndarray:
        """Stay put, the gripper as it is."""
        a = np.zeros(7)
        a[6] = self._grip
        return a

    def move(self, target_fn, R_des_fn=None, grip: float | None = None, tol: float = 0.006,
             rot_tol: float = 0.05, max_steps: int = 80, speed: float = 1.0, settle: float = 0.004,
             quiet: bool = False):
        """Servo until the grip site is within tol of target_fn(priv) (re-evaluated every step)."""
        grip = self._grip if grip is None else grip
        for _ in range(max_steps):
            p = self.p()
            target = np.asarray(target_fn(p) if callable(target_fn) else target_fn, dtype=float)
            R_des = R_des_fn(p) if callable(R_des_fn) else R_des_fn
            pos = p["eef_pos"]
            vel = 0.0 if self._prev_pos is None else np.linalg.norm(pos - self._prev_pos)
            rot_ok = R_des is None or np.linalg.norm(rot_err(R_des, p["eef_mat"])) < rot_tol
            if np.linalg.norm(target - pos) < tol and rot_ok and vel < settle:
                return True
            yield self.servo(p, target, R_des, grip, speed)
        if not quiet:
            p = self.p()
            self.say(f"move timed out: at {np.round(p['eef_pos'], 3)} target {np.round(target, 3)}")
        return False

    def gripper(self, grip: float, steps: int = 8):
        """Open or close while holding the current pose."""
        p = self.p()
        target, R = p["eef_pos"].copy(), p["eef_mat"].copy()
        for _ in range(steps):
            yield self.servo(self.p(), target, R, grip)

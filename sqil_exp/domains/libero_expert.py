"""A scripted LIBERO expert that plans from privileged simulator state (``LiberoEnv.privileged()``).

What it reads: the parsed BDDL goal (``(On bowl_1 plate_1)``, ``(In soup_1 basket_1_contain_region)``,
``(Open cabinet_1_middle_region)``, ``(TurnOn stove_1)``...), the world-frame surface points of every object's
collision geoms (so grasp height, closing direction and clearance come from the real geometry), region sites
and joint positions.  It never reads the instruction text.

How it acts: a sequence of skills (pick-and-place, push, open / close a drawer, turn a knob, put a mug into a
microwave by its handle and swing the door shut) built from the goal predicates, each a generator of
OSC_POSE actions that servo the grip site to way-points computed from the *current* state every step (so a
slipping object or a moving drawer is followed).  Deterministic given the env state.

This module parses the goal and sequences the skills; each skill lives in its own module of
``libero_skills`` (its ``__init__`` lists them), the gripper model in ``libero_skills.geometry``.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

from .libero import LiberoEnv
from .libero_skills.controller import Controller
from .libero_skills.door import close_door, door
from .libero_skills.drawer import close_drawer, drawer_joint, is_open, open_drawer
from .libero_skills.geometry import OPEN
from .libero_skills.grasp import Grasp  # noqa: F401 (re-exported: the planner's result, as printed in the log)
from .libero_skills.insert import insert
from .libero_skills.knob import turn_on
from .libero_skills.place import pick_place, share_sites
from .libero_skills.push import clear_of_drawer, push, push_instead

# the plan's skill names (as logged: ``t=0 plan [('pick_place', (...)), ...]``) -> the skills
SKILLS = {"pick_place": pick_place, "push": push, "open": open_drawer, "close": close_drawer,
          "turn_on": turn_on, "insert": insert, "close_door": close_door}


class ScriptedExpert(Controller):
    """``act(obs) -> action``; call ``reset()`` after every ``env.reset()``."""

    def __init__(self, env: LiberoEnv, verbose: bool = False):
        super().__init__(env, verbose)
        self.reset()

    def reset(self) -> None:
        self._gen: Iterator[np.ndarray] | None = None
        self._grip = OPEN
        self._prev_pos: np.ndarray | None = None
        self.phase = "start"
        self.log: list[str] = []
        self.spots: dict[tuple[str, str], np.ndarray] = {}   # (object, site) -> its offset on a shared site

    def act(self, obs=None) -> np.ndarray:
        if self._gen is None:
            self._gen = self._run()
        try:
            a = next(self._gen)
        except StopIteration:
            self._gen = iter(())
            a = self.hold()
        return np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0)

    def _run(self):
        priv = self.pf()
        plan = self.make_plan(priv)
        self.say(f"plan {plan}")
        for skill, args in plan:
            self.phase = skill
            try:
                yield from SKILLS[skill](self, *args)
            except Exception as e:  # noqa: BLE001 - a skill that cannot cope ends the attempt, not the episode
                self.say(f"skill {skill}{args} failed: {type(e).__name__}: {e}")
                break
        self.phase = "done"
        # hold position until the episode ends
        while True:
            yield self.hold()

    def make_plan(self, priv: dict) -> list[tuple[str, tuple]]:
        """Skills from the BDDL goal: open / turn on first, then pick-and-place (or push, or insert into an
        enclosure with a hinged door), close last. Not scripted (``NotImplementedError`` naming the predicate):
        opening a hinged door."""
        first, middle, last = [], [], []
        for pred in priv["goal"]:
            kind = pred[0].lower()
            if kind == "in" and door(priv, (priv["sites"].get(pred[2]) or {}).get("parent")):
                middle.append(("insert", (pred[1], pred[2])))     # into an enclosure with a hinged door
            elif kind in ("on", "in"):
                src, target = pred[1], pred[2]
                drawer = drawer_joint(priv, target)
                if drawer is not None and not is_open(self.env, priv, target) and ("open", (target,)) not in first:
                    # put something into a closed drawer: open it, after sliding the object out of the way if
                    # the opened drawer would hang over it
                    spot = clear_of_drawer(self, priv, target, src)
                    if spot is not None:
                        first.append(("push", (src, spot)))
                    first.append(("open", (target,)))
                if push_instead(self.env, priv, src, target):
                    middle.append(("push", (src, target)))
                else:
                    middle.append(("pick_place", (src, target, kind)))
            elif kind == "close" and door(priv, pred[1]):
                last.append(("close_door", (pred[1],)))
            elif kind == "open" and door(priv, pred[1]):
                raise NotImplementedError(f"goal predicate {pred} is not scripted: opening a hinged door")
            elif kind in ("open", "close"):
                (first if kind == "open" else last).append((kind, (pred[1],)))
            elif kind == "turnon":
                first.append(("turn_on", (pred[1],)))
            else:
                raise NotImplementedError(f"goal predicate {pred} is not scripted")
        share_sites(priv, middle, self.spots)
        return first + middle + last

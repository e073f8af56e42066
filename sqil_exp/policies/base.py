"""The policy contract: the few hooks the pipeline asks of a policy, and the registry of policy kinds.

A policy kind lives in ``sqil_exp/policies/<kind>/``: ``config.py`` (its settings dataclass, torch-free,
the ``policy=<kind>`` schema) and ``model.py`` (the network, a :class:`Policy` registered with
``@register_policy("<kind>")``). Generic code (training, saliency, quantizers, evaluation, deployment)
reaches a policy only through these hooks:

- ``forward(obs[, action])`` -> the action head's parameters; ``teacher_forced`` policies (token decoders)
  take the demo action too. ``head.nll(out, action)`` is the BC loss (Eq. 1), ``head.distance(out, target, D)``
  the distillation distance (Eq. 6); ``aux_loss(out)`` an extra per-state imitation term or None.
- ``act(obs)`` -> the action executed in the simulator (batched). ``act_batch(obs)``: the same, each
  row with the bits a batch-1 ``act`` gives it (lockstep evaluation; by default :class:`RowExact`).
- ``fit_data_stats(demos, policy_cfg)``: what the policy learns from the demos before training
  (normalisers, tokenizers), called once by FP training; ``action_targets(demos)``: what BC regresses
  per demo step (the action; a chunk policy: the next H actions).
- ``distill_target(obs, action, student_out)``: the (teacher) policy's output the distillation term
  compares the student's ``out`` with (its forward on the same inputs; a flow policy: its velocity
  at the student's own noisy point).
- ``saliency_output(obs, score)`` -> the function of observations whose change SIS measures (Eq. 4).
- ``quant_spec(parts)`` (optional): the layers, scale groups and rotation points a quantizer may touch
  (``sqil_exp.quant.spec``); without it a quantizer sees every linear layer.
- ``export_kind``: the deployment exporter (``sqil_exp.deploy``) that ships it.
- ``obs_keys`` (optional): the observation keys it reads (None: every key); evaluation leaves out of
  the env what it never reads (``Domain.eval_env_cfg``: a LIBERO camera's render).
The settings dataclass declares ``distances`` and ``saliency_scores``: the D and SIS scores it offers, so a
config asking for another is refused before any work; and ``lockstep``: whether its ``act_batch`` is
exact, so evaluation may step ``eval.lockstep`` envs together.
"""
from __future__ import annotations

import importlib
from typing import Callable

from torch import nn

from . import known_kinds

POLICIES: dict[str, type["Policy"]] = {}


def register_policy(kind: str):
    """Class decorator: ``policy.kind=<kind>`` builds this class (its ``from_config``)."""
    def deco(cls: type) -> type:
        POLICIES[kind] = cls
        cls.kind = kind
        return cls
    return deco


def policy_class(kind: str) -> type["Policy"]:
    """The registered class of a policy kind, importing ``sqil_exp.policies.<kind>.model`` on first use."""
    if kind not in POLICIES:
        try:
            importlib.import_module(f"sqil_exp.policies.{kind}.model")
        except ModuleNotFoundError as e:
            if e.name and e.name.startswith(f"sqil_exp.policies.{kind}"):
                raise ValueError(f"policy.kind: unknown policy {kind!r} (known: {', '.join(known_kinds())})") from None
            raise
    return POLICIES[kind]


class Policy(nn.Module):
    """Defaults of the hooks above; a policy overrides what it needs, and defines the classmethod
    ``from_config(policy_cfg, obs_shape, act_dim)`` (``obs_shape``: the state dimension, or a dict of
    per-key shapes for dict observations)."""

    kind: str = ""
    teacher_forced: bool = False
    obs_keys: list[str] | None = None
    export_kind: str = "onnx_int8"

    def fit_data_stats(self, demos, policy_cfg) -> None:
        """Nothing to learn from the demos before training."""

    def act_batch(self, obs):
        """``act`` on a batch, every row bit-equal to a batch-1 ``act`` of it: the linear and conv layers
        computed row by row on the batch-1 kernels (:class:`RowExact`); exact for a network whose other
        operations are elementwise or per row (the MLP, CILRS)."""
        from .row_exact import RowExact

        with RowExact():
            return self.act(obs)

    def action_targets(self, demos):
        """The BC target of each demo step: its action."""
        return demos.actions

    def distill_target(self, obs, action, student_out):
        """The teacher's output for the distillation term: its forward on the student's inputs."""
        return self(obs, action) if self.teacher_forced else self(obs)

    def aux_loss(self, out):
        """An extra per-state imitation term (e.g. CILRS's speed prediction), or None."""
        return None

    def saliency_output(self, obs, score: str = "action") -> Callable:
        """What SIS measures moving when a part of ``obs`` is perturbed: here the action itself."""
        if score != "action":
            raise ValueError(f"saliency.score={score}: {type(self).__name__} offers only 'action'")
        return self.act

"""Quantizers by name, torchao's ``quantize_(model, Config)`` shape: the config (``quantizer.*``, one
class per algorithm in ``sqil_exp.config``) says what, the handler registered under its ``name`` does it.

A handler has two methods:
- ``ptq(policy, cfg, calib, report) -> policy``: quantize the FP policy (in place or not), calibrated on
  ``calib`` (:class:`Calibration`: demo states and their actions); ``report`` takes what the search chose;
- ``prepare_finetune(student, cfg) -> student``: make the PTQ policy trainable for the fine-tune stage;
- ``layout_(policy, cfg) -> policy`` and ``finetune_layout_(student, cfg) -> student`` (default:
  ``prepare_finetune``): the module structure ``ptq`` / ``prepare_finetune`` produce, without calibration,
  so a checkpoint (``sqil_exp.checkpoint``) rebuilds the layout its ``state_dict`` fills;
- ``passes_through = True`` (optional): ``ptq`` returns the FP policy as it is, so a run does not evaluate
  its PTQ policy apart from its FP one (:func:`passes_through`).

``@register_quantizer("name")`` registers a handler class; the handler of ``name`` lives in
``sqil_exp/quant/<name>.py``, imported the first time the name is asked for.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import nn

_HANDLERS: dict[str, Any] = {}


def register_quantizer(name: str) -> Callable:
    def deco(cls):
        _HANDLERS[name] = cls()
        return cls
    return deco


def handler(name: str) -> Any:
    """The handler registered as ``name``; KeyError naming the registered ones if there is none."""
    if name not in _HANDLERS:
        try:
            importlib.import_module(f"{__package__}.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"{__package__}.{name}":
                raise
    if name not in _HANDLERS:
        raise KeyError(f"no quantizer registered as {name!r} (sqil_exp/quant/{name}.py with "
                       f"@register_quantizer({name!r})); registered: {', '.join(sorted(_HANDLERS)) or 'none'}")
    return _HANDLERS[name]


def passes_through(name: str) -> bool:
    """Whether quantizer ``name``'s PTQ policy is its FP policy (``quantizer=none``)."""
    return bool(getattr(handler(name), "passes_through", False))


@dataclass
class Calibration:
    """Demo states (a tensor or a dict of tensors) and their demo actions."""
    obs: Any
    actions: torch.Tensor

    def args(self, policy: torch.nn.Module) -> tuple:
        """The arguments of one forward of ``policy``: a teacher-forced policy also reads the actions."""
        return (self.obs, self.actions) if getattr(policy, "teacher_forced", False) else (self.obs,)

    def __len__(self) -> int:
        return len(self.actions)

    def head(self, n: int | None) -> "Calibration":
        """The first ``n`` samples (all for None)."""
        if n is None or n >= len(self):
            return self
        obs = {k: v[:n] for k, v in self.obs.items()} if isinstance(self.obs, dict) else self.obs[:n]
        return Calibration(obs, self.actions[:n])


class QLoRAFinetune:
    """The fine-tune of a weight-only quantizer, QLoRA: the quantized base stays frozen and LoRA adapters
    train. Its layout (what a checkpoint fills) is the adapters themselves."""

    @staticmethod
    def prepare_finetune(student: nn.Module, cfg: Any) -> nn.Module:
        from .lora import qlora_
        return qlora_(student, cfg)

    finetune_layout_ = prepare_finetune

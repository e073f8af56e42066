"""Policy checkpoints: the ``state_dict`` and the recipe that rebuilds the module it fits, not a pickle.

A ``policy.pt`` holds a dict (``torch.load(f, weights_only=True)`` reads it; no class is unpickled):

- ``format``: ``FORMAT``;
- ``recipe``: what rebuilds the module layout, plain values only: ``policy`` (the resolved policy config,
  ``kind`` first), ``obs_shape`` and ``act_dim`` (what ``make_policy`` takes), and ``transforms``, the
  structural changes made after FP training, in order: ``{"op": "quantize", "quantizer": {...}}`` (the PTQ
  stage: the quantizer config, its ``name`` and fields) and ``{"op": "finetune", "quantizer": {...}}`` (the
  fine-tune's preparation, e.g. QLoRA's adapters);
- ``state_dict``: ``policy.state_dict()``;
- ``extra``: state that is no tensor, ``{module name: module.checkpoint_extra()}`` for every module with that
  hook (the VLA's instruction vocabulary, an LSQ quantizer's sign), given back by ``load_checkpoint_extra``.
  Not torch's ``get_extra_state``: a non-tensor ``state_dict`` entry breaks ``torch.onnx.export``'s tracing;
- ``frozen``: the parameters that do not require gradients; ``training``: the modules in training mode.

:func:`load_policy` rebuilds ``make_policy(policy, obs_shape, act_dim)``, applies each transform's layout
without calibration (the quantizer handler's ``layout_`` / ``finetune_layout_``), then
``load_state_dict(strict=True)`` and the extra state: the same tensors, the same outputs bit for bit. A file
that is a pickled ``nn.Module`` (what the stages wrote before) loads as it always did.

``python -m sqil_exp.checkpoint show <policy.pt>`` prints a file's format and recipe.
"""
from __future__ import annotations

import pickle
from dataclasses import asdict, fields, is_dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .errors import UserError

FORMAT = "sqil_exp.policy/1"


# ----------------------------------------------------------------------------- the recipe
def plain(cfg: Any) -> Any:
    """A config (dataclass, DictConfig, mapping) as plain dicts, lists and scalars."""
    if is_dataclass(cfg) and not isinstance(cfg, type):
        return plain(asdict(cfg))
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf
        if isinstance(cfg, (DictConfig, ListConfig)):
            return OmegaConf.to_container(cfg, resolve=True)
    except ImportError:   # pragma: no cover
        pass
    if isinstance(cfg, dict):
        return {str(k): plain(v) for k, v in cfg.items()}
    if isinstance(cfg, (list, tuple, torch.Size)):
        return [plain(v) for v in cfg]
    if hasattr(cfg, "item") and not isinstance(cfg, (str, bytes)):   # numpy scalars
        return cfg.item()
    return cfg


def recipe(policy_cfg: Any, obs_shape: Any, act_dim: int, transforms: list | tuple = ()) -> dict:
    """The recipe of an FP policy built by ``make_policy(policy_cfg, obs_shape, act_dim)``, then ``transforms``."""
    return {"policy": plain(policy_cfg), "obs_shape": plain(obs_shape), "act_dim": int(act_dim),
            "transforms": list(transforms)}


def demo_shapes(demos) -> tuple[Any, int]:
    """(obs_shape, act_dim) as FP training builds the policy from ``demos``: the state dimension of vector
    observations, or each key's shape for dict observations."""
    obs = demos.obs
    shape = {k: tuple(v.shape[1:]) for k, v in obs.items()} if isinstance(obs, dict) else int(obs.shape[-1])
    return shape, int(demos.actions.shape[-1])


def demo_recipe(policy_cfg: Any, demos, transforms: list | tuple = ()) -> dict:
    return recipe(policy_cfg, *demo_shapes(demos), transforms)


def quantize_step(quantizer_cfg: Any) -> dict:
    """The PTQ stage's transform: the handler ``quantizer_cfg.name`` quantized the policy."""
    return {"op": "quantize", "quantizer": plain(quantizer_cfg)}


def finetune_step(quantizer_cfg: Any) -> dict:
    """The fine-tune's transform: the handler's ``prepare_finetune`` made the PTQ policy trainable."""
    return {"op": "finetune", "quantizer": plain(quantizer_cfg)}


# ----------------------------------------------------------------------------- save
def save_policy(policy: nn.Module, path: str | Path, recipe: dict) -> None:
    """Write ``policy`` (its state) and ``recipe`` (what rebuilds its layout) to ``path``."""
    torch.save({"format": FORMAT, "recipe": recipe, "state_dict": policy.state_dict(), "extra": extra_state(policy),
                "frozen": [n for n, p in policy.named_parameters() if not p.requires_grad],
                "training": [n for n, m in policy.named_modules() if m.training]}, Path(path))


def extra_state(policy: nn.Module) -> dict:
    """``{module name: checkpoint_extra()}`` of every module that keeps non-tensor state."""
    return {n: m.checkpoint_extra() for n, m in policy.named_modules() if hasattr(m, "checkpoint_extra")}


# ----------------------------------------------------------------------------- load
def read(path: str | Path) -> dict | nn.Module:
    """The file's content: the checkpoint dict, or the ``nn.Module`` of a legacy pickle."""
    path = Path(path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:   # a legacy pickle of the whole module: classes to unpickle
        obj = torch.load(path, weights_only=False)
        if not isinstance(obj, nn.Module):
            raise UserError(f"{path}: neither a policy checkpoint ({FORMAT}) nor a pickled policy "
                            f"(found {type(obj).__name__}); rerun the stage that writes it") from None
        return obj
    if not (isinstance(obj, dict) and obj.get("format") == FORMAT):
        found = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise UserError(f"{path}: not a policy checkpoint (format {found!r}, expected {FORMAT!r}); "
                        "rerun the stage that writes it, or update sqil_exp if a newer version wrote it")
    return obj


def _dataclass_of(module: Any, pick) -> type | None:
    return next((c for c in vars(module).values() if isinstance(c, type) and is_dataclass(c) and pick(c)), None)


def policy_config(d: dict) -> Any:
    """The typed settings of ``policy.kind=d["kind"]`` (``sqil_exp/policies/<kind>/config.py``) from ``d``;
    a field added since the file was written takes its default."""
    import importlib

    from .policies import known_kinds

    kind = d.get("kind")
    if kind not in known_kinds():
        raise ValueError(f"policy kind {kind!r} is not registered (known: {', '.join(known_kinds())})")
    cls = _dataclass_of(importlib.import_module(f"sqil_exp.policies.{kind}.config"),
                        lambda c: getattr(c, "kind", None) == kind)
    return _typed(cls, d, "policy")


def quantizer_config(d: dict) -> Any:
    """The typed quantizer config of ``d["name"]`` (its schema class in ``sqil_exp.config``)."""
    from . import config

    def subclasses(c):
        for s in c.__subclasses__():
            yield s
            yield from subclasses(s)
    name = d.get("name")
    cls = next((c for c in subclasses(config.QuantizerConfig) if "name" in vars(c) and c.name == name), None)
    if cls is None:
        raise ValueError(f"no quantizer config class named {name!r}")
    return _typed(cls, d, "quantizer")


def _typed(cls: type, d: dict, what: str) -> Any:
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"{what} fields {unknown} unknown to {cls.__name__}")
    return cls(**{k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()})


def rebuild(recipe: dict) -> nn.Module:
    """The module layout ``recipe`` describes, with fresh (meaningless) values; the global RNG is untouched."""
    from .quant.registry import handler
    from .policies import make_policy

    with torch.random.fork_rng(devices=[]):
        obs_shape = recipe["obs_shape"]
        obs_shape = {k: tuple(v) for k, v in obs_shape.items()} if isinstance(obs_shape, dict) else obs_shape
        policy = make_policy(policy_config(recipe["policy"]), obs_shape, recipe["act_dim"])
        for step in recipe.get("transforms", []):
            qcfg = quantizer_config(step["quantizer"])
            h = handler(qcfg.name)
            if step["op"] == "quantize":
                policy = h.layout_(policy, qcfg)
            elif step["op"] == "finetune":
                policy = getattr(h, "finetune_layout_", h.prepare_finetune)(policy, qcfg)
            else:
                raise ValueError(f"unknown transform {step['op']!r} (quantize | finetune)")
    return policy


def load_policy(path: str | Path) -> nn.Module:
    """The policy saved at ``path`` (by :func:`save_policy`, or a legacy pickle), as it was saved."""
    obj = read(path)
    if isinstance(obj, nn.Module):
        return obj
    try:
        policy = rebuild(obj["recipe"])
        policy.load_state_dict(obj["state_dict"], strict=True)
        extra = obj.get("extra", {})
        wanted = {n for n, m in policy.named_modules() if hasattr(m, "checkpoint_extra")}
        if set(extra) != wanted:
            raise KeyError(f"extra state for {sorted(set(extra) ^ wanted)[:5]} missing or unexpected")
        for n, state in extra.items():
            policy.get_submodule(n).load_checkpoint_extra(state)
    except (ValueError, KeyError, TypeError, RuntimeError, AttributeError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UserError(f"{path}: the policy cannot be rebuilt from its recipe ({type(e).__name__}: {first[:300]}); "
                        "the policy or quantizer code changed its layout since the file was written: rerun the "
                        "stage that wrote it (python -m sqil_exp.cache verify --repair, or delete its stage "
                        "folder), or load it with the sqil_exp version that wrote it") from e
    frozen, training = set(obj.get("frozen", ())), set(obj.get("training", ()))
    for n, p in policy.named_parameters():
        p.requires_grad_(n not in frozen)
    for n, m in policy.named_modules():
        m.training = n in training
    return policy


def main(argv: list[str] | None = None) -> int:
    import argparse
    import json

    ap = argparse.ArgumentParser(prog="python -m sqil_exp.checkpoint")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("show", help="the format and recipe of a policy.pt").add_argument("file", type=Path)
    args = ap.parse_args(argv)
    obj = read(args.file)
    if isinstance(obj, nn.Module):
        print(f"{args.file}: a legacy pickle of {type(obj).__module__}.{type(obj).__name__}")
    else:
        print(json.dumps({"format": obj["format"], "recipe": obj["recipe"],
                          "tensors": sum(torch.is_tensor(v) for v in obj["state_dict"].values())}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

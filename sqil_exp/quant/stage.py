"""The quantize stage: the FP policy -> the PTQ policy, by the handler of ``cfg.quantizer.name``."""
from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .registry import Calibration, handler


def quantized(cfg: Any, d: Any, fp: torch.nn.Module, report: dict) -> torch.nn.Module:
    """A PTQ copy of ``fp`` by ``cfg.quantizer``'s handler, calibrated on ``quantizer.calib_samples`` states
    of the demos ``d`` drawn with ``cfg.seed``; ``report`` gets what the handler's search chose."""
    from ..obs import take, to_tensor

    policy = copy.deepcopy(fp)
    q = cfg.quantizer
    rng = np.random.default_rng(cfg.seed)
    idx = np.sort(rng.choice(len(d), min(q.calib_samples, len(d)), replace=False))
    calib = Calibration(to_tensor(take(d.obs, idx)), torch.as_tensor(policy.action_targets(d)[idx]))
    return handler(q.name).ptq(policy, q, calib, report)


def ptq(cfg: Any, demo_file: Path, fp_dir: Path, out: Path) -> dict:
    """Post-training quantization of the FP policy (:func:`quantized`). Writes ``policy.pt`` (and the
    handler's ``report_file`` when it reports what its search chose); returns the action errors on the demo
    states."""
    from ..demos import load_demos
    from ..checkpoint import demo_recipe, load_policy, quantize_step, save_policy
    from ..training import action_errors

    d = load_demos(demo_file)
    fp = load_policy(fp_dir / "policy.pt").eval()
    q = cfg.quantizer
    h = handler(q.name)
    report: dict = {}
    policy = quantized(cfg, d, fp, report)
    save_policy(policy, out / "policy.pt", demo_recipe(cfg.policy, d, [quantize_step(q)]))
    if report:   # e.g. AWQ: the chosen alpha and block-output MSE of every scaled layer group
        (out / getattr(h, "report_file", f"{q.name}_search.json")).write_text(json.dumps(report, indent=1, default=float))
    return action_errors(policy, d, fp)

"""The quantize stage: the FP policy -> the PTQ policy, by the handler of ``cfg.quantizer.name``."""
from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .registry import Calibration, handler


def ptq(cfg: Any, demo_file: Path, fp_dir: Path, out: Path) -> dict:
    """Post-training quantization of the FP policy, calibrated on ``quantizer.calib_samples`` demo states
    drawn with ``cfg.seed``. Writes ``policy.pt`` (and the handler's ``report_file`` when it reports what
    its search chose); returns the action errors on the demo states."""
    from ..demos import load_demos
    from ..obs import take, to_tensor
    from ..checkpoint import demo_recipe, load_policy, quantize_step, save_policy
    from ..training import action_errors

    d = load_demos(demo_file)
    fp = load_policy(fp_dir / "policy.pt").eval()
    policy = copy.deepcopy(fp)
    q = cfg.quantizer
    rng = np.random.default_rng(cfg.seed)
    idx = np.sort(rng.choice(len(d), min(q.calib_samples, len(d)), replace=False))
    calib = Calibration(to_tensor(take(d.obs, idx)), torch.as_tensor(policy.action_targets(d)[idx]))
    h = handler(q.name)
    report: dict = {}
    policy = h.ptq(policy, q, calib, report)
    save_policy(policy, out / "policy.pt", demo_recipe(cfg.policy, d, [quantize_step(q)]))
    if report:   # e.g. AWQ: the chosen alpha and block-output MSE of every scaled layer group
        (out / getattr(h, "report_file", f"{q.name}_search.json")).write_text(json.dumps(report, indent=1, default=float))
    return action_errors(policy, d, fp)

"""What each quantized layer's input grid does to the inputs it sees: the 4-bit grid over the policy's
normalised observation (the first layer's input) against the grids inside the network.

    python scripts/input_grid.py runs/<a DMC run> [more runs] [--stages quantize,finetune] [--every 10]

For each named stage's policy (``stages/<stage>/policy.pt``) and each layer with an input quantizer, on the
run's demo states (every ``--every``-th): the grid's step in units of the input's spread (the median over
the input's dimensions of its std on those states), its range in the same units, the share of input values
outside the range (clipped), and the quantization error's variance over the input's (the noise the grid
adds, as a fraction of the signal). PTQ (``quantize``) sets the range from a calibration batch's extremes;
the fine-tunes (LSQ) train the step.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def grid_rows(policy, states: np.ndarray) -> list[dict]:
    """One row per layer with an input quantizer: its step, range, clipped share and error, on ``states``
    (through the policy's ``act``, or its forward for a bare network)."""
    import torch

    from sqil_exp.quant.fake import QuantLinear

    layers = [(n, m) for n, m in policy.named_modules() if isinstance(m, QuantLinear) and m.aq is not None]
    seen: dict[str, torch.Tensor] = {}
    hooks = [m.register_forward_pre_hook(lambda _, args, n=n: seen.__setitem__(n, args[0].detach()))
             for n, m in layers]
    try:
        with torch.no_grad():
            getattr(policy, "act", policy)(torch.as_tensor(states))
    finally:
        for h in hooks:
            h.remove()
    rows = []
    for name, m in layers:
        x = seen[name].flatten(1)
        aq, step = m.aq, float(m.aq.step.detach().reshape(-1)[0])
        with torch.no_grad():
            err = aq(x) - x
        spread = float(x.std(0).median())
        rows.append({"layer": name, "code": f"{'int' if aq.signed else 'uint'}{aq.bits}",
                     "step / spread": step / spread,
                     "range / spread": f"[{-aq.qn * step / spread:.1f}, {aq.qp * step / spread:.1f}]",
                     "clipped %": 100 * float(((x < -aq.qn * step) | (x > aq.qp * step)).float().mean()),
                     "error var / input var": float(err.var(0).sum() / x.var(0).sum())})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dirs", type=Path, nargs="+")
    ap.add_argument("--stages", default="quantize,finetune", help="stages whose policy.pt to read")
    ap.add_argument("--every", type=int, default=10, help="every n-th demo state")
    args = ap.parse_args()

    import pandas as pd
    import torch
    from omegaconf import OmegaConf

    from sqil_exp.checkpoint import load_policy
    from sqil_exp.demos import load_demos

    torch.set_num_threads(1)
    rows = []
    for run in args.run_dirs:
        cfg = OmegaConf.load(run / ".hydra" / "config.yaml")
        stages = run / "stages"
        states = np.asarray(load_demos(stages / "demos" / "demos.hdf5").obs, np.float32)[::args.every]
        for stage in [s for s in args.stages.split(",") if s]:
            if not (stages / stage / "policy.pt").exists():
                raise SystemExit(f"{run}: no stages/{stage}/policy.pt; name the stages the run has with --stages")
            for row in grid_rows(load_policy(stages / stage / "policy.pt").eval(), states):
                rows.append({"run": run.name, "task": cfg.env.name, "method": cfg.method.name, "stage": stage, **row})
    print(f"{len(args.run_dirs)} run(s); the demo states (every {args.every}-th) as each run's own demos")
    print(pd.DataFrame(rows).to_string(index=False, float_format=lambda v: f"{v:.3g}"))


if __name__ == "__main__":
    main()

"""What each quantized layer's input grid does to the inputs it sees: the 4-bit grid over the policy's
normalised observation (the first layer's input) against the grids inside the network.

    python scripts/input_grid.py runs/<a DMC run> [more runs] [--stages quantize,finetune] [--every 10]
                                 [--ranges max,mse] [--out reports/NAME]

For each named stage's policy (``stages/<stage>/policy.pt``) and each layer with an input quantizer, on the
run's demo states (every ``--every``-th): the grid's step in units of the input's spread (the median over
the input's dimensions of its std on those states), its range in the same units, the share of input values
outside the range (clipped), and the quantization error's variance over the input's (the noise the grid
adds, as a fraction of the signal), and the share of the quantized input that is nonzero (a layer reading
only zeros passes no state on, and its weights get no gradient in a fine-tune). PTQ (``quantize``) sets the
range from a calibration batch's extremes; the fine-tunes (LSQ) train the step. Each policy's action error
to FP on the demo states (``sqil_exp.training.action_errors``) stands beside its layers.

``--ranges max,mse`` adds, per run, the run's FP policy quantized again by the quantize stage's own code
(``sqil_exp.quant.stage.quantized``: the run's quantizer, calibration states and seed) with
``quantizer.weight_range`` and ``act_range`` both set to each value: at two bits a max range can leave a
layer reading zeros (its step is a third of the largest value seen, and a ReLU layer's input has a long
tail). ``--out reports/NAME`` writes ``NAME.csv`` and ``NAME.md``. Nothing is cached or trained.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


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
            q = aq(x)
            err = q - x
        spread = float(x.std(0).median()) or float("nan")   # most of the input's units never vary: no unit
        rows.append({"layer": name, "code": f"{'int' if aq.signed else 'uint'}{aq.bits}",
                     "step / spread": step / spread,
                     "range / spread": f"[{-aq.qn * step / spread:.1f}, {aq.qp * step / spread:.1f}]",
                     "clipped %": 100 * float(((x < -aq.qn * step) | (x > aq.qp * step)).float().mean()),
                     "error var / input var": float(err.var(0).sum() / x.var(0).sum()),
                     "nonzero %": 100 * float((q != 0).float().mean())})
    return rows


def policies(run: Path, stages: list[str], ranges: list[str], demos, fp):
    """``(stage, policy)``: the run's named stages, then its FP policy ``fp`` quantized again with each range
    (calibrated on the run's ``demos``)."""
    from sqil_exp.checkpoint import load_policy

    for stage in stages:
        if not (run / "stages" / stage / "policy.pt").exists():
            raise SystemExit(f"{run}: no stages/{stage}/policy.pt; name the stages the run has with --stages")
        yield stage, load_policy(run / "stages" / stage / "policy.pt").eval()
    if ranges:
        import yaml

        from sqil_exp.config import compose, to_typed
        from sqil_exp.quant.stage import quantized

        overrides = yaml.safe_load((run / ".hydra" / "overrides.yaml").read_text())
        for r in ranges:
            cfg = to_typed(compose(overrides + [f"quantizer.weight_range={r}", f"quantizer.act_range={r}"]))
            yield f"PTQ, {r} ranges", quantized(cfg, demos, fp, {}).eval()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dirs", type=Path, nargs="+")
    ap.add_argument("--stages", default="quantize,finetune", help="stages whose policy.pt to read")
    ap.add_argument("--every", type=int, default=10, help="every n-th demo state")
    ap.add_argument("--ranges", default="", help="the FP policy quantized again with these ranges (max,mse)")
    ap.add_argument("--out", type=Path, help="reports/NAME: write NAME.csv and NAME.md")
    args = ap.parse_args()

    import pandas as pd
    import torch
    from omegaconf import OmegaConf

    from sqil_exp.checkpoint import load_policy
    from sqil_exp.demos import load_demos
    from sqil_exp.training import action_errors

    torch.set_num_threads(1)
    rows = []
    for run in args.run_dirs:
        cfg = OmegaConf.load(run / ".hydra" / "config.yaml")
        stages = run / "stages"
        d = load_demos(stages / "demos" / "demos.hdf5")
        states = np.asarray(d.obs, np.float32)[::args.every]
        fp = load_policy(stages / "fp" / "policy.pt").eval()
        for stage, policy in policies(run, [s for s in args.stages.split(",") if s],
                                      [r for r in args.ranges.split(",") if r], d, fp):
            to_fp = action_errors(policy, d, fp)["action_mse_to_fp"]
            for row in grid_rows(policy, states):
                rows.append({"run": run.name, "task": cfg.env.name, "seed": cfg.seed, "method": cfg.method.name,
                             "stage": stage, **row, "action MSE to FP": to_fp})
    table = pd.DataFrame(rows)
    head = f"{len(args.run_dirs)} run(s); the demo states (every {args.every}-th) as each run's own demos"
    print(head)
    print(table.drop(columns="run").to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    if args.out:
        from sqil_exp.provenance import commit

        args.out.parent.mkdir(parents=True, exist_ok=True)
        table.to_csv(args.out.with_suffix(".csv"), index=False)
        cmd = "python scripts/input_grid.py " + " ".join(str(a) for a in sys.argv[1:])
        args.out.with_suffix(".md").write_text(
            f"# Each quantized layer's input grid\n\nGenerated by `{cmd}` at commit {commit()}; {head} "
            "(in-sample: the fine-tunes and the calibration saw them). Per policy and layer with an input "
            "quantizer: the grid's step and range in units of the input's spread, the share clipped, the "
            "error's variance over the input's, the share of the quantized input that is nonzero; the "
            "policy's action MSE to FP beside.\n\n"
            + table.drop(columns="run").to_markdown(index=False, floatfmt=".3g") + "\n")
        print(f"wrote {args.out.with_suffix('.csv')} and {args.out.with_suffix('.md')}")


if __name__ == "__main__":
    main()

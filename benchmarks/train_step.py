"""Training step cost of the DMC MLP: a baseline commit's code and this tree's, side by side in one run.

    python benchmarks/train_step.py [--baseline 940a96a] [--steps 1000] [--batch 256] [--rounds 3]

Each side runs in its own process, one torch thread, with its own ``sqil_exp`` on ``sys.path``, and
trains through ``training.fit`` as a pipeline stage does (Lightning, the stage's checkpoints and
log), on the same synthetic demos at walker_stand's shape (24 -> 6, 50k states):

- FP BC: the full-precision MLP, BC only (the ``fp`` stage);
- QAT: the MLP with RTN W4A4 fake-quant layers whose LSQ steps train, BC only;
- SQIL: the same plus the FP teacher's distillation, top-20 % states weighted by beta = 2.

A step's cost is the CPU time of ``fit`` to ``--steps`` + 200 steps minus that of ``fit`` to 200
(fresh folders): Lightning's set-up and the first steps' warm-up cancel out. CPU time is the side's
process time, so another load on the machine costs wall time more than this, though not nothing (a
neighbour shares caches and memory bandwidth): the sides run in alternating rounds and each reports
its median (``--rounds``). The same seeds give both
sides the same batches; a quantized fine-tune is chaotic at rounding level (one rounding flip
changes the trajectory), so "numerics" compares where both runs end: the mean loss over the last
10 % of steps, and the two trained policies' action MSE against each other next to each one's to FP.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from episodes import REPO, baseline_tree, cpu_info  # noqa: E402

OBS, ACT, STATES = 24, 6, 50_000
METHODS = ("fp", "qat", "sqil")


def _train(method: str, steps: int, out: Path, batch: int) -> tuple[float, object, float]:
    """CPU seconds of ``fit`` to ``steps``, the trained policy and its final mean loss (one side's code)."""
    import copy

    import torch
    from omegaconf import OmegaConf

    from sqil_exp.config import QuantizerConfig
    from sqil_exp.policies.mlp import GaussianMlpPolicy
    from sqil_exp.quant import quantize_
    from sqil_exp.training import ImitationModule, Objective, _loader, fit

    g = np.random.default_rng(0)
    obs = g.standard_normal((STATES, OBS)).astype(np.float32)
    act = np.tanh(obs[:, :ACT] + 0.1 * g.standard_normal((STATES, ACT))).astype(np.float32)
    weights = np.where(g.random(STATES) < 0.2, 2.0, 1.0).astype(np.float32)
    torch.manual_seed(0)
    fp = GaussianMlpPolicy(OBS, ACT, [256, 256], -5.0, 2.0, std="fixed")
    tc = OmegaConf.create(dict(steps=steps, lr=3e-4, batch_size=batch, weight_decay=0.0, lr_schedule="constant",
                               warmup_steps=0, augment_shift=0, augment_photometric=0.0, ema_decay=0.0,
                               step_lr=None))
    cfg = OmegaConf.create(dict(trainer=dict(checkpoint_every=10 ** 9, log_every=100, progress_bar=False,
                                             accelerator="cpu", devices=1, strategy="auto", precision="32-true")))
    if method == "fp":
        module = ImitationModule(fp, Objective(1.0), 3e-4)
    else:
        student = quantize_(copy.deepcopy(fp), QuantizerConfig(weight_bits=4, act_bits=4), torch.as_tensor(obs[:256]))
        teacher = copy.deepcopy(fp).eval() if method == "sqil" else None
        module = ImitationModule(student, Objective(1.0, 1.0 if method == "sqil" else 0.0, "l2"), 3e-4, teacher=teacher)
    loader = _loader(obs, act, weights if method == "sqil" else np.ones(STATES, np.float32), tc, 0)
    c0 = time.process_time()
    meta = fit(module, loader, cfg, tc, out, method)
    return time.process_time() - c0, module.trained().eval(), float(meta.get("final_loss", float("nan")))


def side(steps: int, batch: int, root: Path) -> dict:
    import torch

    torch.set_num_threads(1)
    probe = torch.as_tensor(np.random.default_rng(1).standard_normal((1000, OBS)).astype(np.float32))
    out = {}
    for m in METHODS:
        short, _, _ = _train(m, 200, root / f"{m}_short", batch)
        long, policy, loss = _train(m, 200 + steps, root / f"{m}_long", batch)
        with torch.no_grad():
            actions = policy.act(probe)
        out[m] = {"ms": 1e3 * (long - short) / steps, "loss": loss, "actions": actions.tolist()}
    return out


def run_side(code: Path, steps: int, batch: int, tmp: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(code), "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, __file__, "--side", str(tmp), "--steps", str(steps), "--batch", str(batch)],
                         cwd=code, env=env, capture_output=True, text=True)
    if out.returncode:
        sys.exit(f"a side failed in {code}:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", default="940a96a", help="the commit whose code is the old side")
    ap.add_argument("--steps", type=int, default=1000, help="steps timed per method (beyond the first 200)")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=3, help="old and new runs, alternating; each side's median")
    ap.add_argument("--side", metavar="DIR", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.side:
        print(json.dumps(side(args.steps, args.batch, Path(args.side))))
        return
    print(cpu_info())
    with tempfile.TemporaryDirectory() as tmp:
        old_code = baseline_tree(args.baseline, Path(tmp) / "baseline")
        runs: dict[str, list[dict]] = {"old": [], "new": []}
        for r in range(args.rounds):     # alternating, so a change of load on the machine falls on both sides
            for label in (("old", "new") if r % 2 == 0 else ("new", "old")):
                code = old_code if label == "old" else REPO
                (Path(tmp) / f"{label}{r}").mkdir()
                runs[label].append(run_side(code, args.steps, args.batch, Path(tmp) / f"{label}{r}"))
    sides = {label: {m: {**rs[0][m], "ms": float(np.median([x[m]["ms"] for x in rs]))} for m in METHODS}
             for label, rs in runs.items()}
    o, n = sides["old"], sides["new"]
    fp_new = np.asarray(n["fp"]["actions"])
    print(f"\nMLP {OBS}-256-256-{ACT}, batch {args.batch}, one thread; CPU ms per step through training.fit "
          f"({args.steps} steps, median of {args.rounds} alternating rounds); old = {args.baseline}, new = this tree:")
    print(f"  {'method':8s} {'old ms':>8s} {'new ms':>8s} {'ratio':>6s}   {'old loss':>9s} {'new loss':>9s}   "
          f"{'MSE old-new':>11s} {'MSE old-FP':>10s} {'MSE new-FP':>10s}")
    for m in METHODS:
        a_old, a_new = np.asarray(o[m]["actions"]), np.asarray(n[m]["actions"])
        mse = lambda a, b: float(((a - b) ** 2).mean())  # noqa: E731
        fp_cols = ("-", "-") if m == "fp" else (f"{mse(a_old, fp_new):.2e}", f"{mse(a_new, fp_new):.2e}")
        print(f"  {m:8s} {o[m]['ms']:8.2f} {n[m]['ms']:8.2f} {o[m]['ms'] / n[m]['ms']:5.2f}x   {o[m]['loss']:9.4f} "
              f"{n[m]['loss']:9.4f}   {mse(a_old, a_new):11.2e} {fp_cols[0]:>10s} {fp_cols[1]:>10s}")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

"""What SQIL costs over QAT, measured side by side in one process.

    python benchmarks/objective_cost.py [--obs 24 --act 6 --batch 256 --rounds 20 --steps 25]

Prints (1) the time of one SQIL fine-tuning step over one QAT step (same LSQ W4A4 policy, same
batch; SQIL adds the FP teacher's forward and the weighted distillation), and (2) SIS throughput
(states scored per second, every position perturbed in one batched forward) over plain FP forward
throughput. The two variants alternate in rounds so drift of the machine hits both alike.
"""
from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch

from sqil_exp.config import QuantizerConfig
from sqil_exp.policies.mlp import GaussianMlpPolicy
from sqil_exp.quant import quantize_
from sqil_exp.saliency import DimensionNoise, position_scores
from sqil_exp.training import ImitationModule, Objective


def timed(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--obs", type=int, default=24)      # walker-stand
    ap.add_argument("--act", type=int, default=6)
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--steps", type=int, default=25)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    fp = GaussianMlpPolicy(a.obs, a.act, [a.hidden, a.hidden], -5.0, 2.0, std="fixed").eval()
    obs, act = torch.randn(a.batch, a.obs), torch.rand(a.batch, a.act) * 2 - 1
    weight = torch.where(torch.rand(a.batch) < 0.2, 2.0, 1.0)
    q = quantize_(copy.deepcopy(fp), QuantizerConfig(weight_bits=4, act_bits=4), obs)

    def step_fn(module):
        opt = module.configure_optimizers()

        def step():
            opt.zero_grad(set_to_none=True)
            module.loss(obs, act, weight)["loss"].backward()
            opt.step()
        return step

    qat = step_fn(ImitationModule(copy.deepcopy(q), Objective(1.0, 0.0, "l2"), 3e-4))
    sqil = step_fn(ImitationModule(copy.deepcopy(q), Objective(1.0, 1.0, "l2"), 3e-4, teacher=fp))
    perturb = DimensionNoise("gaussian", torch.ones(a.obs))
    gen = torch.Generator().manual_seed(0)

    def sis():
        position_scores(fp.act, obs, perturb, gen)

    def forward():
        with torch.no_grad():
            fp.act(obs)

    for f in (qat, sqil, sis, forward):  # warm-up
        timed(f, 3)
    t = {"qat": [], "sqil": [], "sis": [], "fp_forward": []}
    for _ in range(a.rounds):
        t["qat"].append(timed(qat, a.steps))
        t["sqil"].append(timed(sqil, a.steps))
        t["sis"].append(timed(sis, a.steps))
        t["fp_forward"].append(timed(forward, a.steps))
    med = {k: statistics.median(v) for k, v in t.items()}
    print(f"policy: MLP {a.obs}-{a.hidden}-{a.hidden}-{a.act}, LSQ W4A4; batch {a.batch}; "
          f"{a.rounds} rounds x {a.steps} calls each, interleaved; torch threads {a.threads}")
    print(f"QAT  step   {med['qat'] * 1e3:8.3f} ms")
    print(f"SQIL step   {med['sqil'] * 1e3:8.3f} ms")
    print(f"SQIL step / QAT step = {med['sqil'] / med['qat']:.2f}x")
    sis_tput, fwd_tput = a.batch / med["sis"], a.batch / med["fp_forward"]
    print(f"SIS scoring {sis_tput:10.0f} states/s ({a.obs} perturbed copies per state, one batched forward)")
    print(f"FP forward  {fwd_tput:10.0f} states/s")
    print(f"SIS throughput / FP forward throughput = {sis_tput / fwd_tput:.3f} "
          f"(the ideal for {a.obs} positions is 1/{a.obs + 1} = {1 / (a.obs + 1):.3f})")


if __name__ == "__main__":
    main()

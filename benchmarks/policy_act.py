"""What a LIBERO policy's action costs, side by side in one process on one thread.

    python benchmarks/policy_act.py [--batches 1,2,4,8,16] [--rounds 3] [--calls 5] [--compile]

Rows: the default compact token VLA (FP, and AWQ-layout INT4 weight-only of its decoder: the layers a
PTQ / QAT / SQIL row evaluates), each at batch sizes B of ``act_batch`` (the lockstep call: B envs a
worker steps together; every row's tokens are the batch-1 ones), in ms per env; and the default
pi0-style flow policy's ``plan`` (prefix + ``integration_steps`` action-expert passes for one chunk) at
batch 1: FP and INT4 (RTN of the prefix decoder and the action expert) in torch, and both exported to
ONNX Runtime (``sqil_exp.deploy.flow_export``; INT4 as MatMulNBits from the codes, int8 compute). Random weights (a step's cost does not depend on them) and random 128x128 camera images;
the variants alternate in rounds so drift of the machine hits them alike; medians are printed.
"""
from __future__ import annotations

import argparse
import copy
import os
import statistics
import time

import numpy as np
import torch

from sqil_exp.policies.flow.model import FlowVLA
from sqil_exp.policies.vla.model import SIZES, make_compact_vla
from sqil_exp.quant.awq import rtn_quantize_

CAMERAS = ["agentview_rgb", "eye_in_hand_rgb"]
PROPRIO = {"ee_pos": 3, "ee_ori": 3, "gripper_states": 2}
INSTRUCTION = "pick up the alphabet soup and place it in the basket"


def observations(b: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    obs = {c: torch.as_tensor(rng.integers(0, 256, (b, 128, 128, 3), dtype=np.uint8)) for c in CAMERAS}
    obs.update({k: torch.as_tensor(rng.normal(size=(b, n)).astype(np.float32)) for k, n in PROPRIO.items()})
    obs["instruction"] = [INSTRUCTION] * b
    return obs


def ms_per_env(fn, obs: dict, calls: int) -> float:
    b = len(obs["instruction"])
    with torch.no_grad():
        fn(obs)
        t0 = time.perf_counter()
        for _ in range(calls):
            fn(obs)
    return 1000 * (time.perf_counter() - t0) / calls / b


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", default="1,2,4,8,16")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--calls", type=int, default=5)
    ap.add_argument("--compile", action="store_true", help="also time a torch.compile'd decode step")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    batches = [int(b) for b in args.batches.split(",")]

    fp = make_compact_vla("default", CAMERAS, action_dim=7, proprio=PROPRIO).eval()
    fp.set_tokenizers(np.random.default_rng(0).uniform(-1, 1, (256, 7)).astype(np.float32), [INSTRUCTION],
                      {k: v.numpy() for k, v in observations(64, 1).items() if k in PROPRIO})
    w4 = rtn_quantize_(copy.deepcopy(fp), 4, 128, "decoder")
    flow = FlowVLA(CAMERAS, action_dim=7, proprio=PROPRIO, **SIZES["default"]).eval()
    flow.instruction_tokenizer.fit([INSTRUCTION])

    cases = {f"token VLA {name}, act_batch B={b}": (p.act_batch, b) for name, p in (("FP", fp), ("INT4", w4))
             for b in batches}
    again = {}    # act_batch decodes a row again alone when a token of it was within TIE_MARGIN of a tie
    for name, p in (("FP", fp), ("INT4", w4)):
        for b in (b for b in batches if b > 1):
            margins: list = []
            with torch.no_grad():
                p.act_tokens(observations(b, 2), margins=margins)
            again[f"token VLA {name}, act_batch B={b}"] = int((torch.stack(margins, 1).amin(1) < p.TIE_MARGIN).sum())
    flow_w4 = rtn_quantize_(copy.deepcopy(flow), 4, 128, "decoder")      # the prefix decoder and the action expert
    from sqil_exp.deploy.flow_export import OrtFlow, export_flow

    plan = f"plan of {flow.horizon} actions ({flow.integration_steps} Euler steps), B=1"
    cases[f"flow policy FP, {plan}"] = (flow.plan, 1)
    cases[f"flow policy INT4 (torch), {plan}"] = (flow_w4.plan, 1)
    cases[f"flow policy FP on ORT, {plan}"] = (OrtFlow(export_flow(flow, "float").graphs, flow).plan, 1)
    cases[f"flow policy INT4 on ORT (MatMulNBits, accuracy 4), {plan}"] = (
        OrtFlow(export_flow(flow_w4, "nbits", 4).graphs, flow_w4).plan, 1)
    # where a batch-1 greedy action of the FP token VLA goes: the ViT, the rest of the prefix, the prefill
    # of the decoder over the prefix, one of the six cached decode steps after the first token
    from sqil_exp.policies.vla.model import KVCache

    one = observations(1, 2)
    x, valid = fp._prefix(one)
    _, cache = fp._decode(x, valid, KVCache())
    token = fp.action_embed(torch.zeros(1, dtype=torch.long))[:, None]

    def decode_step(_):
        step = KVCache()
        step.kv, step.valid, step.n_real = cache.kv, cache.valid, cache.n_real
        fp._decode(token, valid[:, :1], step)

    cases["token VLA FP, B=1: the vision encoder"] = (fp.vision_tokens, 1)
    cases["token VLA FP, B=1: the whole prefix (vision, proprio, instruction)"] = (fp._prefix, 1)
    cases[f"token VLA FP, B=1: the prefill over the prefix's {x.shape[1]} tokens"] = (
        lambda _: fp._decode(x, valid, KVCache()), 1)
    cases[f"token VLA FP, B=1: one cached decode step (of {fp.action_dim - 1})"] = (decode_step, 1)
    if args.compile:     # what torch.compile would buy the decode step, and what it costs to compile
        eager_decode, t0 = fp._decode, time.perf_counter()
        fp._decode = torch.compile(eager_decode, dynamic=True)
        with torch.no_grad():
            decode_step(None)
        print(f"torch.compile of the decode step (dynamic shapes): {time.perf_counter() - t0:.0f} s to compile")
        compiled = fp._decode
        fp._decode = eager_decode

        def compiled_step(_):
            step = KVCache()
            step.kv, step.valid, step.n_real = cache.kv, cache.valid, cache.n_real
            compiled(token, valid[:, :1], step)

        cases["token VLA FP, B=1: one cached decode step, torch.compile"] = (compiled_step, 1)
    times: dict[str, list[float]] = {k: [] for k in cases}
    obs = {b: observations(b, 2) for b in set(batches) | {1}}
    for _ in range(args.rounds):
        for name, (fn, b) in cases.items():
            times[name].append(ms_per_env(fn, obs[b], args.calls))

    from sqil_exp.provenance import cpu_name

    model = cpu_name()
    print(f"CPU: {model}; 1 torch thread; load average {os.getloadavg()[0]:.2f}; median of {args.rounds} rounds "
          f"x {args.calls} calls")
    print(f"  {'policy call':84s} {'ms per env':>10s}  rows decoded again alone")
    for name, ts in times.items():
        print(f"  {name:84s} {statistics.median(ts):10.1f}  {again.get(name, '')}")
    print("(how often a row is near a tie depends on the weights; these are random)")
    counts = {k: round(v / 1e6, 2) for k, v in flow.param_counts().items()}
    print(f"flow policy parameters (M): {counts}")


if __name__ == "__main__":
    main()

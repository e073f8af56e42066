"""Deployment benchmark: batch-1 latency, model size and peak memory of FP32 vs INT8 policies.

    python benchmarks/deploy.py [--run-dir multirun/mujoco/walker_stand/method=sqil,seed=0]
                                [--threads 2] [--n 1000] [--rounds 10] [--sections mlp,cnn,vla]
                                [--cnn-sizes 64x128,128x128] [--cnn-widths 64] [--no-rss]
                                [--vla-sizes small,deploy] [--vla-n 1000] [--vla-deploy-n 100]
                                [--out reports/deploy]

Sections (one function each; a new one is one more entry in SECTIONS):

- ``mlp``: the DMC policy of a finished run (default: a walker or cartpole SQIL run under
  multirun/mujoco): ORT FP32 (its FP policy), ORT INT8 with the run's learned W4A4 codes in int8
  containers (``sqil_exp.deploy``), ORT INT8 ``quantize_static`` of the FP policy, and PyTorch's
  CPU paths: eager FP32, eager fake-quant (what training runs), ``torch.ao`` dynamic int8 Linear,
  and torchao int8 dynamic if it imports. Inputs: demo states of the run.
- ``cnn``: a CILRS-sized CNN, the ResNet-18 layout (BasicBlock, stages [2, 2, 2, 2], widths
  64-512 or ``--cnn-widths``, BatchNorm) on 4 input channels at each ``--cnn-sizes``, global
  average pool and a 512-256-3 head; random weights (seed 0), quantized with ``quantize_`` at W8A8 per-channel on
  random calibration images; ORT FP32, ORT INT8 learned (our export), ORT INT8 quantize_static,
  torch eager FP32. Inputs: 16 random images, cycled.
- ``vla``: the compact VLA (``policies/vla.py``) at each ``--vla-sizes`` (``small`` = default, and
  ``deploy``, FP32 decoder ~308 MB), random weights (seed 0), quantized by ``rtn_quantize_``
  (decoder linears, group 128; INT4 and INT8), exported by ``sqil_exp.deploy.vla_export`` as
  three ORT graphs (vision, prefill, decode; MatMulNBits from the quantizer's own codes) and run
  by ``OrtVla``. One row per stage (vision encoder + projector; prefill; decode = argmax of a_0
  plus the 6 KV-cache steps for a_1..a_6; the whole action step obs -> 7 actions) and precision
  (FP32; INT4 at accuracy_level 4 and 0; INT4 with prefill at 0 and decode at 4; INT8 at 4), plus
  torch eager rows of the action step. ``--vla-n`` calls per row for small, ``--vla-deploy-n`` for
  deploy. The decode rows carry the decoder weight bytes read per KV step, the bandwidth that
  achieves, and two streaming bandwidths measured in the same process (a 512 MiB numpy copy and a
  batch-1 torch matrix-vector product over a 640 MiB FP32 matrix), before and after the timing.
  Inputs: 16 random observations (uint8 images of both cameras, instructions of 4 lengths), cycled.

Latency: each input is one ``run`` call at batch 1; the models of a section alternate in rounds
(``--rounds``, order reversed every other round) so that drift of the machine hits all of them;
median and p90 over ``--n`` calls each, after 20 warm-up calls. Peak memory: each model is loaded
and run 20 times in a fresh subprocess; reported is its peak RSS (VmHWM) after minus before
loading it (after the runtime's own imports). Speed-up and size ratio are against the ORT FP32
row of the same model.
"""
from __future__ import annotations

import argparse
import copy
import csv
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CHILD_RUNS = 20


# ---------------------------------------------------------------- one row of the table
@dataclass
class Candidate:
    model: str                       # e.g. "walker_stand MLP 24-256-256-6"
    runtime: str                     # "onnxruntime 1.32.0" / "torch 2.13.0 eager" ...
    precision: str                   # "FP32", "INT8 W4A4 (learned)", ...
    run: Callable[[int], Any]        # run(i): one batch-1 call on input i
    n_inputs: int
    size_bytes: int
    child: dict                      # how a fresh process rebuilds it (peak memory)
    baseline: bool = False           # the ORT FP32 row the ratios refer to
    note: str = ""
    calls: int | None = None         # calls for this group (default --n)
    warmup: int | None = None        # warm-up calls (default 20)
    extra: dict = field(default_factory=dict)   # more columns of its row (the vla section's)
    child_folder: str | None = None  # vla: the deployment folder (decode profile)
    inputs_obs: list | None = None   # vla: its observations
    times: list[float] = field(default_factory=list)
    cpu: list[float] = field(default_factory=list)      # process CPU time per call (all threads)
    rss: dict | None = None


# ---------------------------------------------------------------- the CILRS-sized CNN
def resnet18_layout(in_ch: int = 4, out: int = 3, seed: int = 0, width: int = 64):
    """ResNet-18 layout (no torchvision): 7x7/2 stem, max pool, BasicBlock stages [2, 2, 2, 2] at
    widths w, 2w, 4w, 8w (w = 64: torchvision's and CILRS's; conf/policy/cilrs.yaml trains w = 8),
    global average pool, head 8w-256-out. BN statistics randomised so the folded scales are not
    all one."""
    import torch
    import torch.nn.functional as F
    from torch import nn

    class BasicBlock(nn.Module):
        def __init__(self, cin, cout, stride):
            super().__init__()
            self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
            self.bn1 = nn.BatchNorm2d(cout)
            self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
            self.bn2 = nn.BatchNorm2d(cout)
            self.down = (nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
                         if stride != 1 or cin != cout else None)

        def forward(self, x):
            y = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
            return F.relu(y + (x if self.down is None else self.down(x)))

    class ResNet18Layout(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv1 = nn.Conv2d(in_ch, width, 7, 2, 3, bias=False)
            self.bn1 = nn.BatchNorm2d(width)
            blocks, c = [], width
            for cout, stride in ((width, 1), (2 * width, 2), (4 * width, 2), (8 * width, 2)):
                blocks += [BasicBlock(c, cout, stride), BasicBlock(cout, cout, 1)]
                c = cout
            self.blocks = nn.Sequential(*blocks)
            self.head = nn.Sequential(nn.Linear(c, 256), nn.ReLU(), nn.Linear(256, out))

        def forward(self, x):
            x = F.max_pool2d(F.relu(self.bn1(self.conv1(x))), 3, 2, 1)
            return self.head(torch.flatten(F.adaptive_avg_pool2d(self.blocks(x), 1), 1))

    torch.manual_seed(seed)
    m = ResNet18Layout()
    g = torch.Generator().manual_seed(seed)
    for mod in m.modules():
        if isinstance(mod, nn.BatchNorm2d):
            c = mod.num_features
            mod.weight.data = 0.5 + torch.rand(c, generator=g)
            mod.bias.data = 0.1 * torch.randn(c, generator=g)
            mod.running_mean.data = 0.1 * torch.randn(c, generator=g)
            mod.running_var.data = 0.5 + 1.5 * torch.rand(c, generator=g)
    return m.eval()


# ---------------------------------------------------------------- builders shared with the child process
def build_torch(spec: dict):
    """A torch model and its batch-1 call, from a child spec (also used in-process)."""
    import torch

    kind = spec["build"]
    if kind == "policy":                              # a saved policy.pt, optionally quantized here
        from sqil_exp.checkpoint import load_policy
        model = load_policy(spec["path"]).eval()
        if spec.get("quant") == "ao_dynamic":
            import torch.ao.quantization as tq
            model = tq.quantize_dynamic(model, {torch.nn.Linear}, dtype=torch.qint8)
        elif spec.get("quant") == "torchao":
            from torchao.quantization import Int8DynamicActivationInt8WeightConfig, quantize_
            quantize_(model, Int8DynamicActivationInt8WeightConfig())
        fn = model.act
    elif kind == "cnn":
        model = resnet18_layout(seed=spec.get("seed", 0), width=spec.get("width", 64))
        fn = model
    else:
        raise ValueError(kind)
    return model, fn


def peak_rss_kb() -> int:
    """This process's peak resident set (VmHWM). Not ru_maxrss: Linux carries that over from the
    parent across fork + exec, so a child started by a large parent reports the parent's peak."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def vla_observations(cameras: list[str], image_size: int, n: int = 16, seed: int = 0) -> list[dict]:
    """n batch-1 observations: random uint8 images of every camera, instructions of 4 lengths."""
    rng = np.random.default_rng(seed)
    return [{**{c: rng.integers(0, 256, (1, image_size, image_size, 3), dtype=np.uint8) for c in cameras},
             "instruction": np.array([VLA_INSTRUCTIONS[i % len(VLA_INSTRUCTIONS)]])} for i in range(n)]


VLA_INSTRUCTIONS = ["pick up the black bowl between the plate and the ramekin and place it on the plate",
                    "put the mug on the plate", "open the top drawer of the cabinet",
                    "turn on the stove and put the moka pot on it"]


def child_main(spec: dict) -> None:
    """Fresh process: import the runtime, note the peak RSS, load the model, run it, note it again."""
    import warnings

    warnings.filterwarnings("ignore")
    if spec["kind"] == "vla_ort":           # the three sessions of an OrtVla folder, CHILD_RUNS action steps
        import onnxruntime  # noqa: F401
        import torch
        torch.set_num_threads(spec["threads"])
        from sqil_exp.deploy.vla_export import OrtVla
        base = peak_rss_kb()
        r = OrtVla.load(spec["path"], threads=spec["threads"])
        obs = vla_observations(r.cameras, r.image_size, 1)[0]
        for _ in range(CHILD_RUNS):
            r.act(obs)
        print(json.dumps({"baseline_kb": base, "peak_kb": peak_rss_kb()}))
        return
    if spec["kind"] == "vla_torch":         # a saved CompactVLA, CHILD_RUNS act calls
        import torch
        torch.set_num_threads(spec["threads"])
        import sqil_exp.policies.vla  # noqa: F401
        import sqil_exp.quant.awq  # noqa: F401
        base = peak_rss_kb()
        policy = torch.load(spec["path"], weights_only=False).eval()
        obs = vla_observations(policy.cameras, policy.vision.image_size, 1)[0]
        with torch.inference_mode():
            for _ in range(CHILD_RUNS):
                policy.act(obs)
        print(json.dumps({"baseline_kb": base, "peak_kb": peak_rss_kb()}))
        return
    if spec["kind"] == "ort":
        import onnxruntime as ort
        base = peak_rss_kb()
        so = ort.SessionOptions()
        so.intra_op_num_threads = spec["threads"]
        so.log_severity_level = 3
        sess = ort.InferenceSession(spec["path"], so, providers=["CPUExecutionProvider"])
        x = np.random.default_rng(0).standard_normal(spec["shape"]).astype(np.float32)
        name = sess.get_inputs()[0].name
        for _ in range(CHILD_RUNS):
            sess.run(None, {name: x})
    else:
        import torch
        torch.set_num_threads(spec["threads"])
        if spec.get("quant") == "torchao":
            import torchao  # noqa: F401  (its import belongs to the baseline)
        import sqil_exp.policies.mlp  # noqa: F401
        base = peak_rss_kb()
        _, fn = build_torch(spec)
        x = torch.randn(spec["shape"])
        with torch.inference_mode():
            for _ in range(CHILD_RUNS):
                fn(x)
    peak = peak_rss_kb()
    print(json.dumps({"baseline_kb": base, "peak_kb": peak}))


def measure_rss(c: Candidate) -> dict:
    p = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(c.child)],
                       capture_output=True, text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    if p.returncode != 0:
        return {"error": p.stderr.strip().splitlines()[-1] if p.stderr.strip() else f"exit {p.returncode}"}
    r = json.loads(p.stdout.strip().splitlines()[-1])
    return {"peak_mb": (r["peak_kb"] - r["baseline_kb"]) / 1024, "abs_peak_mb": r["peak_kb"] / 1024,
            "baseline_mb": r["baseline_kb"] / 1024}


# ---------------------------------------------------------------- helpers
def ort_candidate(model: str, precision: str, path: Path, inputs: np.ndarray, threads: int, note: str = "",
                  baseline: bool = False) -> Candidate:
    import onnxruntime as ort

    from sqil_exp.deploy import ort_session

    sess = ort_session(path, threads=threads)
    name = sess.get_inputs()[0].name
    feeds = [{name: inputs[i:i + 1]} for i in range(len(inputs))]
    return Candidate(model, f"onnxruntime {ort.__version__}", precision, lambda i: sess.run(None, feeds[i]),
                     len(feeds), path.stat().st_size,
                     {"kind": "ort", "path": str(path), "threads": threads, "shape": [1, *inputs.shape[1:]]},
                     baseline=baseline, note=note)


def torch_candidate(model: str, precision: str, spec: dict, inputs: np.ndarray, threads: int, workdir: Path,
                    runtime: str = "eager", note: str = "") -> Candidate:
    import torch

    m, fn = build_torch(spec)
    xs = [torch.as_tensor(inputs[i:i + 1]) for i in range(len(inputs))]
    f = workdir / f"{abs(hash((model, precision)))}.pt"
    try:
        torch.save(m.state_dict(), f)
        size = f.stat().st_size
    except Exception:        # some quantized tensor subclasses do not serialise: size unknown
        size = 0

    def run(i):
        with torch.inference_mode():
            return fn(xs[i])

    return Candidate(model, f"torch {torch.__version__.split('+')[0]} {runtime}", precision, run, len(xs), size,
                     {"kind": "torch", "threads": threads, "shape": [1, *inputs.shape[1:]], **spec}, note=note)


def find_run_dir() -> Path | None:
    for task in ("walker_stand", "cartpole_balance"):
        d = ROOT / "multirun" / "mujoco" / task / "method=sqil,seed=0"
        if (d / "stages" / "finetune" / "policy.pt").exists():
            return d
    return None


# ---------------------------------------------------------------- sections
def mlp_section(a, workdir: Path) -> list[Candidate]:
    import onnx
    import torch

    from sqil_exp.deploy import export_qdq, open_run, static_ptq, torch_to_onnx
    from sqil_exp.deploy.common import load_policies
    from sqil_exp.demos import load_demos

    run_dir = Path(a.run_dir) if a.run_dir else find_run_dir()
    if run_dir is None:
        raise SystemExit("no finished SQIL run found under multirun/mujoco; pass --run-dir")
    run = open_run(run_dir)
    d = load_demos(run.demos)
    states = d.obs[np.random.default_rng(0).permutation(len(d))[:a.n]]
    fp, q = load_policies(run)
    widths = [m.in_features for m in fp.net if isinstance(m, torch.nn.Linear)] + [fp.net[-1].out_features]
    qc = run.cfg.quantizer
    name = f"{run.cfg.env.name} MLP {'-'.join(map(str, widths))}"
    ex = torch.as_tensor(states[:1])
    paths = {"fp32": workdir / "mlp_fp32.onnx", "learned": workdir / "mlp_int8_learned.onnx",
             "static": workdir / "mlp_int8_static.onnx"}
    onnx.save(torch_to_onnx(fp, ex), paths["fp32"])
    onnx.save(export_qdq(q, ex, calib=states[:512])[0], paths["learned"])
    onnx.save(static_ptq(onnx.load(paths["fp32"]), states[:512])[0], paths["static"])
    wa = f"W{qc.weight_bits}A{qc.act_bits}"
    cands = [
        ort_candidate(name, "FP32", paths["fp32"], states, a.threads, baseline=True),
        ort_candidate(name, f"INT8 kernels, learned {wa} codes", paths["learned"], states, a.threads,
                      note=f"{run.cfg.method.name} run's LSQ steps and codes ({wa}) in int8 containers"),
        ort_candidate(name, "INT8 W8A8 quantize_static", paths["static"], states, a.threads,
                      note="ORT QDQ per-channel, calibrated on 512 demo states"),
        torch_candidate(name, "FP32", {"build": "policy", "path": str(run.fp_policy)}, states, a.threads, workdir),
        torch_candidate(name, f"fake-quant {wa} (float)", {"build": "policy", "path": str(run.q_policy)}, states,
                        a.threads, workdir, note="the training-time graph"),
        torch_candidate(name, "INT8 dynamic (Linear)", {"build": "policy", "path": str(run.fp_policy),
                                                        "quant": "ao_dynamic"}, states, a.threads, workdir,
                        runtime="torch.ao dynamic", note="torch.ao.quantization.quantize_dynamic (deprecated API)"),
    ]
    try:
        import torchao  # noqa: F401
        cands.append(torch_candidate(name, "INT8 dynamic W8A8", {"build": "policy", "path": str(run.fp_policy),
                                                                 "quant": "torchao"}, states, a.threads, workdir,
                                     runtime=f"torchao {torchao.__version__}",
                                     note="Int8DynamicActivationInt8WeightConfig, eager"))
    except Exception as e:   # noqa: BLE001
        print(f"torchao not usable here ({type(e).__name__}: {e}); its row is left out", file=sys.stderr)
    return cands


def cnn_section(a, workdir: Path) -> list[list[Candidate]]:
    import onnx
    import torch

    from sqil_exp.config import QuantizerConfig
    from sqil_exp.deploy import QdqOptions, export_qdq, static_ptq, torch_to_onnx
    from sqil_exp.quant import quantize_

    groups = []
    for width in (int(v) for v in a.cnn_widths.split(",")):
        fp = resnet18_layout(seed=0, width=width)
        for size in a.cnn_sizes.split(","):
            h, w = (int(v) for v in size.lower().split("x"))
            name = f"ResNet-18 layout CNN, width {width}, 4x{h}x{w}"
            g = torch.Generator().manual_seed(1)
            calib = torch.randn(16, 4, h, w, generator=g)
            inputs = torch.randn(16, 4, h, w, generator=g).numpy()
            q = quantize_(copy.deepcopy(fp), QuantizerConfig(weight_bits=8, act_bits=8, granularity="channel"), calib)
            paths = {k: workdir / f"cnn{width}_{h}x{w}_{k}.onnx" for k in ("fp32", "learned", "exact", "static")}
            onnx.save(torch_to_onnx(fp, calib[:1]), paths["fp32"])
            onnx.save(export_qdq(q, calib[:1], calib=calib.numpy())[0], paths["learned"])
            onnx.save(export_qdq(q, calib[:1], opts=QdqOptions(conv="integer"))[0], paths["exact"])
            onnx.save(static_ptq(onnx.load(paths["fp32"]), calib.numpy(), batch=4)[0], paths["static"])
            groups.append([
                ort_candidate(name, "FP32", paths["fp32"], inputs, a.threads, baseline=True),
                ort_candidate(name, "INT8 W8A8, learned codes, QLinearConv", paths["learned"], inputs, a.threads,
                              note="quantize_ (RTN W8A8 per-channel, random calibration) exported by sqil_exp.deploy "
                                   "with conv=qlinear (int32 bias, 8-bit residual adds)"),
                ort_candidate(name, "INT8 W8A8, learned codes, ConvInteger", paths["exact"], inputs, a.threads,
                              note="the same codes with conv=integer (the deploy default: float bias and residual "
                                   "adds, the fake-quant actions exactly)"),
                ort_candidate(name, "INT8 W8A8 quantize_static", paths["static"], inputs, a.threads,
                              note="ORT QDQ per-channel, 16 random calibration images"),
                torch_candidate(name, "FP32", {"build": "cnn", "seed": 0, "width": width}, inputs, a.threads,
                                workdir),
            ])
    return groups


def stream_bandwidth(threads: int, reps: int = 5) -> dict:
    """Two streaming figures of this machine, now: a 512 MiB -> 512 MiB numpy copy (read + write bytes
    per second) and a batch-1 matrix-vector product over a 640 MiB FP32 matrix in torch (matrix bytes
    read per second, ``threads`` threads); median of ``reps``."""
    import torch

    torch.set_num_threads(threads)
    def seconds(fn) -> float:              # median of reps calls, after one warm-up call
        fn()
        t = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            t.append(time.perf_counter() - t0)
        return float(np.median(t))

    src = np.ones(512 * 2 ** 20 // 4, np.float32)
    dst = np.empty_like(src)
    copy_gbps = 2 * src.nbytes / seconds(lambda: np.copyto(dst, src)) / 1e9  # noqa: F821 (timed before the del)
    del src, dst
    w = torch.ones(16384, 10240)
    x = torch.ones(10240)
    gemv_gbps = w.numel() * 4 / seconds(lambda: torch.mv(w, x)) / 1e9
    return {"numpy_copy_gbps": copy_gbps, "torch_gemv_gbps": gemv_gbps, "gemv_matrix_mb": w.numel() * 4 / 2 ** 20}


def _graph_bytes(model) -> int:
    from onnx import helper
    return sum(int(np.prod(t.dims)) * helper.tensor_dtype_to_np_dtype(t.data_type).itemsize
               for t in model.graph.initializer)


def _folder_bytes(folder: Path) -> int:
    return sum(f.stat().st_size for f in folder.iterdir() if f.suffix in (".onnx", ".bin"))


VLA_STAGES = ("vision encoder + projector", "prefill", "decode: a_0 argmax + 6 KV steps",
              "action step (obs -> 7 actions)")


def vla_section(a, workdir: Path) -> list[list[Candidate]]:
    import onnxruntime as ort
    import torch

    from sqil_exp.deploy.vla_export import (GRAPHS, OrtVla, decode_weight_bytes, export_vla, save_graphs, save_meta,
                                            set_accuracy_level)
    from sqil_exp.policies.vla import make_compact_vla
    from sqil_exp.quant.awq import rtn_quantize_

    torch.set_num_threads(a.threads)
    groups = []
    for size in a.vla_sizes.split(","):
        torch.manual_seed(0)
        cams = ["agentview_rgb", "eye_in_hand_rgb"]
        fp = make_compact_vla(size, cams)
        fp.set_tokenizers(np.random.default_rng(0).normal(size=(2000, 7)), VLA_INSTRUCTIONS)
        fp.eval()
        gs = a.vla_group
        q4 = rtn_quantize_(copy.deepcopy(fp), bits=4, group_size=gs)
        q8 = rtn_quantize_(copy.deepcopy(fp), bits=8, group_size=gs)
        qb = rtn_quantize_(copy.deepcopy(fp), bits=4, group_size=gs, parts="both")   # quantizer.parts=both
        pc = fp.param_counts()
        name = (f"CompactVLA {size} ({pc['decoder'] / 1e6:.1f}M decoder, {pc['vision'] / 1e6:.1f}M vision params, "
                f"FP32 decoder {pc['decoder'] * 4 / 1e6:.0f} MB)")
        e4 = export_vla(q4, "nbits", accuracy_level=4)
        variants = {   # precision -> (graphs, policy, note)
            "FP32": (export_vla(fp, "float").graphs, fp, "ORT MatMul (sgemm / sgemv)"),
            f"INT4 g{gs}, accuracy_level 4": (e4.graphs, q4, "MatMulNBits bits=4, A quantized to int8 per block"),
            f"INT4 g{gs}, accuracy_level 0": ({g: set_accuracy_level(e4.graphs[g], 0) for g in GRAPHS}, q4,
                                            "MatMulNBits bits=4, fp32 compute"),
            f"INT4 g{gs}, prefill acc 0 + decode acc 4": (
                {"vision": e4.graphs["vision"], "prefill": set_accuracy_level(e4.graphs["prefill"], 0),
                 "decode": e4.graphs["decode"]}, q4, "the faster level for each graph"),
            f"INT8 g{gs}, accuracy_level 4": (export_vla(q8, "nbits", accuracy_level=4).graphs, q8,
                                            "MatMulNBits bits=8, A quantized to int8 per block"),
            f"INT4 g{gs} decoder + vision, accuracy_level 4": (
                export_vla(qb, "nbits", accuracy_level=4).graphs, qb,
                "MatMulNBits bits=4 in the decoder and the ViT blocks (quantizer.parts=both; projector FP32)"),
            f"INT4 g{gs}, int8 GEMM prefill": (
                export_vla(q4, "nbits", accuracy_level=4, prefill="int8").graphs, q4,
                "decode MatMulNBits bits=4 (acc 4); prefill DynamicQuantizeMatMul over per-channel int8 copies"),
            f"INT4 g{gs} decoder + vision, int8 GEMM prefill": (
                export_vla(qb, "nbits", accuracy_level=4, prefill="int8").graphs, qb,
                "decode MatMulNBits bits=4 (acc 4); ViT blocks and prefill DynamicQuantizeMatMul (int8 copies)"),
        }
        obs = vla_observations(cams, fp.vision.image_size)
        n = a.vla_deploy_n if size == "deploy" else a.vla_n
        warm = 3 if size == "deploy" else 20
        cands: list[Candidate] = []
        runtime = f"onnxruntime {ort.__version__}"
        for prec, (graphs, pol, note) in variants.items():
            folder = workdir / f"vla_{size}_{abs(hash(prec))}"
            save_graphs(graphs, folder)
            save_meta(pol, folder)
            r = OrtVla.load(folder, threads=a.threads)
            imgs = [r.images(o) for o in obs]
            ids = [r.instruction_ids(o) for o in obs]
            vis = [r.encode(x) for x in imgs]
            pre = [r.prefill(v, i) for v, i in zip(vis, ids)]
            dec_bytes = decode_weight_bytes(graphs["decode"])["matmul_weights"]
            base = prec == "FP32"
            mixed = "prefill acc 0" in prec
            stage_runs = [(VLA_STAGES[0], lambda i, r=r, imgs=imgs: r.encode(imgs[i]), _graph_bytes(graphs["vision"]),
                           {}),
                          (VLA_STAGES[1], lambda i, r=r, vis=vis, ids=ids: r.prefill(vis[i], ids[i]),
                           _graph_bytes(graphs["prefill"]), {}),
                          (VLA_STAGES[2], lambda i, r=r, pre=pre: r.decode(*pre[i]), _graph_bytes(graphs["decode"]),
                           {"decode_weight_bytes_per_step": dec_bytes}),
                          (VLA_STAGES[3], lambda i, r=r: r.act(obs[i]), _folder_bytes(folder), {})]
            if mixed:
                stage_runs = stage_runs[3:]      # its stages are the acc-0 prefill and the acc-4 decode rows
            for stage, run, nbytes, extra in stage_runs:
                whole = stage == VLA_STAGES[3]
                cands.append(Candidate(
                    f"{name}: {stage}", runtime, prec, run, len(obs), nbytes,
                    {"kind": "vla_ort", "path": str(folder), "threads": a.threads} if whole else {},
                    baseline=base, note=note + ("" if whole else "; bytes: this graph's weights"), calls=n,
                    warmup=warm, extra={"section": "vla", "size": size, "stage": stage, **extra},
                    child_folder=str(folder) if extra else None, inputs_obs=obs))
        torch_rows = [("FP32", fp, "eager policy.act")]
        if size != "deploy":
            torch_rows.append((f"INT4 g{gs} fake-quant (float)", q4,
                               "eager policy.act; dequantizes every weight per call"))
        for prec, pol, note in torch_rows:
            f = workdir / f"vla_{size}_torch_{abs(hash(prec))}.pt"
            torch.save(pol, f)

            def run(i, pol=pol):
                with torch.inference_mode():
                    return pol.act(obs[i])

            cands.append(Candidate(f"{name}: {VLA_STAGES[3]}", f"torch {torch.__version__.split('+')[0]} eager", prec,
                                   run, len(obs), f.stat().st_size,
                                   {"kind": "vla_torch", "path": str(f), "threads": a.threads}, note=note, calls=n,
                                   warmup=warm, extra={"section": "vla", "size": size, "stage": VLA_STAGES[3]}))
        groups.append(cands)
    return groups


def decode_profile(folder: str, obs: list[dict], threads: int, actions: int = 10) -> dict[str, float]:
    """ORT's profiler on the decode session: ms per KV step by op type (top 8, the rest summed)."""
    import onnxruntime as ort

    from sqil_exp.deploy.vla_export import OrtVla

    r = OrtVla.load(folder, threads=threads)
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads, so.log_severity_level = threads, 1, 3
    so.enable_profiling = True
    so.profile_file_prefix = str(Path(folder) / "decode_profile")
    r.sessions["decode"] = ort.InferenceSession(str(Path(folder) / "decode.onnx"), so,
                                                providers=["CPUExecutionProvider"])
    for i in range(actions):
        r.act_tokens(obs[i % len(obs)])
    f = Path(r.sessions["decode"].end_profiling())
    per: dict[str, float] = {}
    for e in json.loads(f.read_text()):
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
            op = e["args"]["op_name"]
            per[op] = per.get(op, 0.0) + e["dur"] / 1e3 / (actions * 6)
    f.unlink()
    top = dict(sorted(per.items(), key=lambda kv: -kv[1])[:8])
    top["other ops"] = sum(per.values()) - sum(top.values())
    return top


def vla_after_timing(cands: list[Candidate], bw_before: dict, bw_after: dict) -> None:
    """Decode rows: achieved weight bandwidth next to the measured streaming bandwidths."""
    for c in cands:
        c.extra.update({f"bw_before_{k}": v for k, v in bw_before.items() if k.endswith("gbps")})
        c.extra.update({f"bw_after_{k}": v for k, v in bw_after.items() if k.endswith("gbps")})
        b = c.extra.get("decode_weight_bytes_per_step")
        if b:
            step = float(np.median(c.times)) / 6
            c.extra["decode_step_ms"] = step * 1e3
            c.extra["decode_weight_gbps"] = b / step / 1e9


SECTIONS: dict[str, Callable] = {"mlp": mlp_section, "cnn": cnn_section, "vla": vla_section}


# ---------------------------------------------------------------- measurement
def interleaved(cands: list[Candidate], n: int, rounds: int, warmup: int = 20) -> None:
    for c in cands:
        for i in range(warmup):
            c.run(i % c.n_inputs)
    per = max(n // rounds, 1)
    for r in range(rounds):
        for c in (cands if r % 2 == 0 else cands[::-1]):
            for j in range(per):
                i = (r * per + j) % c.n_inputs
                c0, t0 = time.process_time(), time.perf_counter()
                c.run(i)
                t1, c1 = time.perf_counter(), time.process_time()
                c.times.append(t1 - t0)
                c.cpu.append(c1 - c0)


def machine() -> dict:
    cpu = "unknown"
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        field_ = lambda key: next(l.split(":", 1)[1].strip() for l in lines if l.split(":")[0].strip() == key)
        cpu = f"{field_('model name')} (family {field_('cpu family')}, model {field_('model')})"
    except (OSError, StopIteration):
        pass
    try:
        flags = next(l for l in Path("/proc/cpuinfo").read_text().splitlines() if l.startswith("flags")).split()
    except (OSError, StopIteration):
        flags = []
    pc = Path("/sys/class/powercap")
    zones = sorted(p.name for p in pc.iterdir()) if pc.exists() else []
    energy = (f"/sys/class/powercap has {zones}" if zones else
              "/sys/class/powercap " + ("is empty" if pc.exists() else "does not exist") +
              ": no energy counters (RAPL) are exposed, so energy is not measured")
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True).stdout.strip() or "unknown"
        dirty = bool(subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True,
                                    text=True).stdout.strip())
    except OSError:
        commit, dirty = "unknown", False
    return {"cpu": cpu, "cores": os.cpu_count(), "simd": [f for f in ("avx2", "fma", "avx512f", "avx512_vnni",
                                                                       "avx_vnni", "amx_int8", "amx_bf16",
                                                                       "hypervisor") if f in flags],
            "energy": energy, "commit": commit + (" (uncommitted changes)" if dirty else ""),
            "loadavg": Path("/proc/loadavg").read_text().split()[:3] if Path("/proc/loadavg").exists() else []}


def table(cands: list[Candidate]) -> list[dict]:
    rows = []
    base = {c.model: c for c in cands if c.baseline}
    for c in cands:
        t = np.array(c.times) * 1e3
        b = base.get(c.model)
        med = float(np.median(t))
        rows.append({
            "model": c.model, "runtime": c.runtime, "precision": c.precision,
            "latency_median_ms": med, "latency_p90_ms": float(np.percentile(t, 90)), "calls": len(t),
            "speedup_vs_fp32": float(np.median(np.array(b.times) * 1e3) / med) if b else None,
            "model_mb": c.size_bytes / 1e6 if c.size_bytes else None,
            "size_ratio": (c.size_bytes / b.size_bytes) if b and c.size_bytes else None,
            "peak_rss_mb": (c.rss or {}).get("peak_mb"), "abs_peak_rss_mb": (c.rss or {}).get("abs_peak_mb"),
            "cpu_ms_median": float(np.median(c.cpu) * 1e3),
            "note": c.note + (f"; rss error: {c.rss['error']}" if c.rss and "error" in c.rss else ""),
            **c.extra,
        })
    return rows


def _f(v, fmt):
    return "-" if v is None else format(v, fmt)


def write(rows: list[dict], info: dict, a, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
        w.writeheader()
        w.writerows(rows)
    lines = [
        f"Command: `{info['command']}`",
        f"Git commit: {info['commit']}",
        f"Machine: {info['cpu']}, {info['cores']} cores ({', '.join(info['simd'])}; "
        + ("VNNI: int8 weights" if any("vnni" in f for f in info["simd"]) else
           "no VNNI: MLAS's x86 U8S8 kernels saturate int16 pair sums, so the learned export stores 8-bit "
           "weights as uint8 (zero point 128, U8U8 kernels); quantize_static uses 7-bit weights (reduce_range)")
        + f"); threads used: ORT intra-op {a.threads}, torch {a.threads}",
        f"Energy: {info['energy']}.",
        f"Load average before / after: {' '.join(info['load_before'])} / {' '.join(info['load_after'])}"
        " (1, 5, 15 min): another process was running unless these are near 0.",
        f"Latency: batch 1, {a.n} calls per model (vla section: the calls column of its table), interleaved in "
        f"{a.rounds} rounds; speed-up and size ratio "
        "vs the ORT FP32 row of the same model; peak RSS: peak resident set (VmHWM) of a fresh process after "
        f"loading and {CHILD_RUNS} runs, minus before loading (after the runtime's imports).",
        "",
        "| model | runtime | precision | latency median ms | p90 ms | speed-up vs FP32 | model MB | size ratio "
        "| peak RSS MB | CPU ms/call | note |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in [r for r in rows if r.get("section") != "vla"]:      # the vla rows have their own table below
        lines.append(f"| {r['model']} | {r['runtime']} | {r['precision']} | {r['latency_median_ms']:.3f} | "
                     f"{r['latency_p90_ms']:.3f} | {_f(r['speedup_vs_fp32'], '.2f')} | {_f(r['model_mb'], '.3f')} | "
                     f"{_f(r['size_ratio'], '.3f')} | {_f(r['peak_rss_mb'], '.1f')} | {r['cpu_ms_median']:.3f} | {r['note']} |")
    lines += vla_markdown([r for r in rows if r.get("section") == "vla"])
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")


def vla_markdown(rows: list[dict]) -> list[str]:
    """The vla section's own table (stages, decode bandwidth) and the deployment goals as measured ratios."""
    if not rows:
        return []
    out = ["", "## VLA (CompactVLA, ORT three-graph deployment)", "",
           "Stage rows: `model MB` is the weights of that stage's graph (prefill and decode hold the same decoder "
           "weights); action-step rows: the deployment folder on disk (3 graphs + one weights.bin holding each "
           "tensor once) and peak RSS of a fresh process running 20 action steps with all three sessions. "
           "Decode: a_0 is the argmax of the prefill's logits, a_1..a_6 take one KV-cache step each; "
           "`ms/step` = decode median / 6; `GB/s` = decoder weight bytes the decode graph's matrix products "
           "read per step (MatMulNBits packed codes + scales + zero points, FP32 MatMul weights: lm_head) / ms/step.",
           "",
           "| size | stage | runtime | precision | calls | median ms | p90 ms | speed-up vs FP32 | model MB | size ratio "
           "| peak RSS MB | decode ms/step | weight MB/step | weight GB/s | note |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        wb = r.get("decode_weight_bytes_per_step")
        out.append(f"| {r['size']} | {r['stage']} | {r['runtime']} | {r['precision']} | {r['calls']} | "
                   f"{r['latency_median_ms']:.2f} | {r['latency_p90_ms']:.2f} | {_f(r['speedup_vs_fp32'], '.2f')} | "
                   f"{_f(r['model_mb'], '.1f')} | {_f(r['size_ratio'], '.3f')} | {_f(r['peak_rss_mb'], '.1f')} | "
                   f"{_f(r.get('decode_step_ms'), '.2f')} | {_f(wb / 1e6 if wb else None, '.1f')} | "
                   f"{_f(r.get('decode_weight_gbps'), '.2f')} | {r['note']} |")
    for size in dict.fromkeys(r["size"] for r in rows):
        rs = [r for r in rows if r["size"] == size]
        r0 = rs[0]
        out += ["", f"Streaming bandwidth measured in the same process, {size} group, before / after its timing: "
                f"numpy 512 MiB copy {r0['bw_before_numpy_copy_gbps']:.2f} / {r0['bw_after_numpy_copy_gbps']:.2f} "
                f"GB/s (read + write), torch batch-1 GEMV over a 640 MiB FP32 matrix "
                f"{r0['bw_before_torch_gemv_gbps']:.2f} / {r0['bw_after_torch_gemv_gbps']:.2f} GB/s (matrix read)."]
        for r in rs:
            prof = r.get("decode_profile_ms_per_step")
            if prof:
                tot = sum(prof.values())
                out.append(f"- decode step, {r['precision']} (ORT profiler, kernel time {tot:.2f} ms per KV step): "
                           + ", ".join(f"{k} {v:.2f} ms ({100 * v / tot:.0f}%)" for k, v in prof.items()))
    dep = [r for r in rows if r["size"] == "deploy"] or rows
    size = dep[0]["size"]

    def get(stage, prec, key, runtime="onnxruntime"):
        for r in dep:
            if r["stage"].startswith(stage) and r["precision"] == prec and r["runtime"].startswith(runtime):
                return r.get(key)
        return None

    a4 = next((r["precision"] for r in dep if r["precision"].startswith("INT4")
               and r["precision"].endswith("level 4") and "vision" not in r["precision"]), "")
    mixed = next((r["precision"] for r in dep if "prefill acc 0" in r["precision"]), "")
    both = next((r["precision"] for r in dep if r["precision"].endswith("decoder + vision, accuracy_level 4")), "")
    whole_b = get("action step", both, "speedup_vs_fp32")
    size_b = get("action step", both, "size_ratio")
    fast = {r["precision"]: r for r in dep if r["precision"].endswith("int8 GEMM prefill")
            and r["stage"].startswith("action step")}
    dec = get("decode", a4, "speedup_vs_fp32")
    whole = get("action step", a4, "speedup_vs_fp32")
    whole_m = get("action step", mixed, "speedup_vs_fp32")
    size_r = get("action step", a4, "size_ratio")
    dec_r = get("decode", a4, "size_ratio")
    fp_step = get("decode", "FP32", "decode_weight_bytes_per_step")
    q_step = get("decode", a4, "decode_weight_bytes_per_step")
    step_r = q_step / fp_step if fp_step and q_step else None
    best_step = [v for v in (whole, whole_m, whole_b) if v is not None] + [r["speedup_vs_fp32"] for r in fast.values()]
    best_step = best_step or [0]
    ok = lambda v, t, ge=True: "-" if v is None else ("met" if (v >= t if ge else v <= t) else "not met")  # noqa: E731
    out += ["", f"Targets (the deployment goals, at the {size} size, ORT INT4 vs ORT FP32, measured ratios):", "",
            "| target | measured | |", "|---|---|---|",
            f"| INT4 decode >= 6x FP32 | {_f(dec, '.2f')}x (accuracy_level 4) | {ok(dec, 6)} |",
            f"| whole action step >= 4x | {_f(whole, '.2f')}x (accuracy_level 4); {_f(whole_m, '.2f')}x "
            f"(prefill acc 0 + decode acc 4); {_f(whole_b, '.2f')}x (decoder + vision INT4, accuracy_level 4)"
            + "".join(f"; {r['speedup_vs_fp32']:.2f}x ({p}, {r['size_ratio']:.3f} of FP32 on disk)"
                      for p, r in fast.items())
            + f" | {ok(max(best_step), 4)} |",
            f"| INT4 model bytes <= 1/6 of FP32 | {_f(size_r, '.3f')} of FP32 on disk (decoder linears INT4; vision, "
            f"projector, embeddings, lm_head FP32); decode graph's weights {_f(dec_r, '.3f')}; weights its matrix "
            f"products read per step (decoder linears + lm_head) {_f(step_r, '.3f')}; decoder + vision INT4: "
            f"{_f(size_b, '.3f')} of FP32 on disk | {ok(size_r, 1 / 6, ge=False)} (folder); "
            f"{ok(dec_r, 1 / 6, ge=False)} (decode graph); {ok(step_r, 1 / 6, ge=False)} (per step); "
            f"{ok(size_b, 1 / 6, ge=False)} (folder, decoder + vision) |"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run-dir", default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--sections", default="mlp,cnn,vla")
    ap.add_argument("--cnn-sizes", default="64x128,128x128")
    ap.add_argument("--cnn-widths", default="64", help="ResNet widths, e.g. 64,8 (8: conf/policy/cilrs.yaml)")
    ap.add_argument("--vla-sizes", default="small,deploy", help="policies/vla.py SIZES")
    ap.add_argument("--vla-group", type=int, default=128, help="rtn_quantize_ group size (vla section)")
    ap.add_argument("--vla-n", type=int, default=1000, help="calls per row, vla section (small)")
    ap.add_argument("--vla-deploy-n", type=int, default=100, help="calls per row, vla section (deploy size)")
    ap.add_argument("--no-rss", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "reports" / "deploy"))
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child_main(json.loads(a.child))
        return
    import warnings

    import torch

    warnings.filterwarnings("ignore")
    torch.set_num_threads(a.threads)
    info = machine()
    info["command"] = "python benchmarks/deploy.py " + " ".join(sys.argv[1:])
    info["load_before"] = info.pop("loadavg")
    all_rows = []
    with tempfile.TemporaryDirectory(prefix="sqil_deploy_bench_") as tmp:
        workdir = Path(tmp)
        for sec in a.sections.split(","):
            built = SECTIONS[sec](a, workdir)
            groups = built if built and isinstance(built[0], list) else [built]
            for cands in groups:
                print(f"[{sec}] {cands[0].model}: {len(cands)} models, {cands[0].calls or a.n} calls each",
                      file=sys.stderr)
                bw0 = stream_bandwidth(a.threads) if sec == "vla" else None
                interleaved(cands, cands[0].calls or a.n, a.rounds,
                            warmup=20 if cands[0].warmup is None else cands[0].warmup)
                if sec == "vla":
                    vla_after_timing(cands, bw0, stream_bandwidth(a.threads))
                    for c in cands:
                        if c.extra.get("decode_weight_bytes_per_step") and c.child_folder:
                            c.extra["decode_profile_ms_per_step"] = decode_profile(c.child_folder, c.inputs_obs,
                                                                                   a.threads)
                if not a.no_rss:
                    for c in cands:
                        if c.child:
                            c.rss = measure_rss(c)
                rows = table(cands)
                all_rows += rows
                info["load_after"] = Path("/proc/loadavg").read_text().split()[:3]
                write(all_rows, info, a, Path(a.out))      # after every model: a cut-short run keeps its rows
                for r in rows:
                    print(f"  {r['runtime']:<24} {r['precision']:<34} median {r['latency_median_ms']:8.3f} ms  "
                          f"p90 {r['latency_p90_ms']:8.3f}  x{_f(r['speedup_vs_fp32'], '.2f')}  "
                          f"{_f(r['model_mb'], '.3f')} MB  rss {_f(r['peak_rss_mb'], '.1f')} MB", file=sys.stderr)
                del cands
    print(f"wrote {Path(a.out).with_suffix('.md')} and .csv", file=sys.stderr)


if __name__ == "__main__":
    main()

"""Deployment benchmark: batch-1 latency, model size and peak memory of FP32 vs INT8 policies.

    python benchmarks/deploy.py [--run-dir multirun/mujoco/walker_stand/method=sqil,seed=0]
                                [--threads 2] [--n 1000] [--rounds 10] [--sections mlp,cnn]
                                [--cnn-sizes 64x128,128x128] [--cnn-widths 64] [--no-rss]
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
        model = torch.load(spec["path"], weights_only=False).eval()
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


def child_main(spec: dict) -> None:
    """Fresh process: import the runtime, note the peak RSS, load the model, run it, note it again."""
    import warnings

    warnings.filterwarnings("ignore")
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
    from sqil_exp.demos import load_demos

    run_dir = Path(a.run_dir) if a.run_dir else find_run_dir()
    if run_dir is None:
        raise SystemExit("no finished SQIL run found under multirun/mujoco; pass --run-dir")
    run = open_run(run_dir)
    d = load_demos(run.demos)
    states = d.obs[np.random.default_rng(0).permutation(len(d))[:a.n]]
    fp = torch.load(run.fp_policy, weights_only=False).eval()
    q = torch.load(run.q_policy, weights_only=False).eval()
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
    from sqil_exp.deploy import export_qdq, static_ptq, torch_to_onnx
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
            paths = {k: workdir / f"cnn{width}_{h}x{w}_{k}.onnx" for k in ("fp32", "learned", "static")}
            onnx.save(torch_to_onnx(fp, calib[:1]), paths["fp32"])
            onnx.save(export_qdq(q, calib[:1], calib=calib.numpy())[0], paths["learned"])
            onnx.save(static_ptq(onnx.load(paths["fp32"]), calib.numpy(), batch=4)[0], paths["static"])
            groups.append([
                ort_candidate(name, "FP32", paths["fp32"], inputs, a.threads, baseline=True),
                ort_candidate(name, "INT8 W8A8, learned codes", paths["learned"], inputs, a.threads,
                              note="quantize_ (RTN W8A8 per-channel, random calibration) exported by sqil_exp.deploy"),
                ort_candidate(name, "INT8 W8A8 quantize_static", paths["static"], inputs, a.threads,
                              note="ORT QDQ per-channel, 16 random calibration images"),
                torch_candidate(name, "FP32", {"build": "cnn", "seed": 0, "width": width}, inputs, a.threads,
                                workdir),
            ])
    return groups


SECTIONS: dict[str, Callable] = {"mlp": mlp_section, "cnn": cnn_section}   # a "vla" section goes here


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
                                                                       "avx_vnni", "hypervisor") if f in flags],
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
        })
    return rows


def _f(v, fmt):
    return "-" if v is None else format(v, fmt)


def write(rows: list[dict], info: dict, a, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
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
        f"Latency: batch 1, {a.n} calls per model, interleaved in {a.rounds} rounds; speed-up and size ratio "
        "vs the ORT FP32 row of the same model; peak RSS: peak resident set (VmHWM) of a fresh process after "
        f"loading and {CHILD_RUNS} runs, minus before loading (after the runtime's imports).",
        "",
        "| model | runtime | precision | latency median ms | p90 ms | speed-up vs FP32 | model MB | size ratio "
        "| peak RSS MB | CPU ms/call | note |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['model']} | {r['runtime']} | {r['precision']} | {r['latency_median_ms']:.3f} | "
                     f"{r['latency_p90_ms']:.3f} | {_f(r['speedup_vs_fp32'], '.2f')} | {_f(r['model_mb'], '.3f')} | "
                     f"{_f(r['size_ratio'], '.3f')} | {_f(r['peak_rss_mb'], '.1f')} | {r['cpu_ms_median']:.3f} | {r['note']} |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run-dir", default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--sections", default="mlp,cnn")
    ap.add_argument("--cnn-sizes", default="64x128,128x128")
    ap.add_argument("--cnn-widths", default="64", help="ResNet widths, e.g. 64,8 (8: conf/policy/cilrs.yaml)")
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
                print(f"[{sec}] {cands[0].model}: {len(cands)} models, {a.n} calls each", file=sys.stderr)
                interleaved(cands, a.n, a.rounds)
                if not a.no_rss:
                    for c in cands:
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

"""Deploy a finished run: export its policies to ONNX, check the INT8 model against the run's own
fake-quant policy on demo states and in the simulator, and write ``<run_dir>/deploy/check.json``.

    python -m sqil_exp.deploy run_dir=multirun/mujoco/walker_stand/method=sqil,seed=0 [key=value ...]

Files written to ``<run_dir>/deploy/`` (or ``out=...``):

- ``fp32.onnx``: the run's FP policy;
- ``fakequant_fp32.onnx``: its fake-quant policy as float ops (Div, Clip, Round, Mul), for reference;
- ``int8_learned.onnx`` (``mode=learned``, the default): the learned integer codes and LSQ steps
  in QDQ / integer-op form (see :mod:`sqil_exp.deploy.onnx_export`);
- ``int8_static_ptq.onnx`` (``mode=static_ptq``): onnxruntime's ``quantize_static`` of the FP
  policy, calibrated on demo states, what a user without our fake-quant layers would ship;
- ``*.optimized.onnx``: the graph ORT actually runs after its optimizations (machine-specific,
  for inspection: which integer kernels run);
- ``check.json``: one entry per mode.

A run whose policy is a ``CompactVLA`` (an awq / quarot run) goes to :func:`sqil_exp.deploy.vla_export.deploy_vla`
instead: INT4 / INT8 weight-only ``MatMulNBits`` graphs (vision, prefill, decode) built from the
run's own codes, checked token by token against its torch policy on demo states and in paired
LIBERO episodes;
``accuracy_level``, ``lora``, ``prefill`` and ``vla_batch`` are its keys, ``bits`` does not apply (the codes'
width is the run's).
"""
from __future__ import annotations

import json
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from .onnx_export import DeployError, QdqOptions, cpu_u8s8_saturates

MODES = ("learned", "static_ptq")


@dataclass
class DeployConfig:
    run_dir: str = "???"
    mode: str = "learned"            # learned (the run's own codes and steps) | static_ptq (ORT's quantize_static)
    bits: int = 8                    # integer kernel width; 8 is the one ORT's CPU QDQ kernels run
    policy: str = "auto"             # the fake-quant policy: auto (finetune, else quantize) | finetune | quantize
    out: Optional[str] = None        # default <run_dir>/deploy
    check_states: int = 1000         # demo states for the action-equality check
    calib_states: int = 512          # demo states for calibration (disjoint from the check states when possible)
    tol: float = 1e-4                # |action difference| above which a state counts as different
    rollout: int = 10                # simulator episodes of the INT8 model and its reference (0: skip)
    threads: int = 1                 # ORT intra-op threads for the checks
    seed: int = 0                    # which demo states are drawn
    act_dtype: str = "uint8"         # learned mode: activation container (uint8 | int8)
    weight_dtype: str = "auto"       # learned mode: weight container (auto | int8 | uint8)
    linear: str = "integer"          # learned mode: integer (MatMulInteger, float bias) | qdq (QGemm, int32 bias)
    requant: str = "calibrated"      # learned mode: conv outputs without an exact next grid: calibrated | float
    fine_bias: bool = True           # learned mode: finer int32 conv-bias grid via a code multiplier
    conv: str = "integer"            # learned mode: integer (ConvInteger, float bias: exact) | qlinear (QLinearConv)
    per_channel: bool = True         # static_ptq: per-channel weights
    reduce_range: Optional[bool] = None   # static_ptq: 7-bit weights; null: on for x86 without VNNI
    accuracy_level: int = 4          # VLA: MatMulNBits accuracy_level (4: int8 compute; 0: fp32 compute)
    lora: str = "side"               # VLA: LoRA as an FP32 side path (side) | re-rounded onto the base grid (requant)
    prefill: str = "nbits"           # VLA: nbits (MatMulNBits in every graph) | int8 (int8 GEMMs in vision + prefill)
    vla_batch: int = 16              # VLA: states per ORT / torch call in the check

    def check(self) -> None:
        if self.run_dir in ("???", "", None):
            raise DeployError("run_dir: required, e.g. run_dir=multirun/mujoco/walker_stand/method=sqil,seed=0")
        if self.mode not in MODES:
            raise DeployError(f"mode: {self.mode!r}; one of {' | '.join(MODES)}")
        if self.bits != 8:
            raise DeployError(f"bits={self.bits}: only 8 is supported (ORT's CPU QDQ kernels are 8-bit; a run's "
                              "4-bit codes are exported in 8-bit containers; INT4 MatMulNBits is weight-only)")
        if self.policy not in ("auto", "finetune", "quantize"):
            raise DeployError(f"policy: {self.policy!r}; auto | finetune | quantize")
        for key in ("check_states", "calib_states"):
            if getattr(self, key) < 1:
                raise DeployError(f"{key}: must be >= 1")
        if self.rollout < 0 or self.threads < 1 or self.tol <= 0:
            raise DeployError("rollout must be >= 0, threads >= 1, tol > 0")
        if self.accuracy_level not in (0, 1, 2, 3, 4) or self.lora not in ("side", "requant") or self.vla_batch < 1:
            raise DeployError("accuracy_level must be 0..4, lora side | requant, vla_batch >= 1")
        if self.prefill not in ("nbits", "int8"):
            raise DeployError(f"prefill: {self.prefill!r}; nbits (MatMulNBits in every graph) | int8 (int8 GEMMs "
                              "over per-channel copies of the codes in the vision and prefill graphs)")

    def qdq_options(self) -> QdqOptions:
        return QdqOptions(self.act_dtype, self.weight_dtype, self.linear, self.requant, self.fine_bias, self.conv)


# ---------------------------------------------------------------- the run folder
@dataclass
class RunFolder:
    path: Path
    cfg: Any                    # the composed config as saved by Hydra (OmegaConf)
    fp_policy: Path
    q_policy: Path | None
    q_stage: str | None
    demos: Path
    episodes: Path | None       # the evaluate stage's episodes.jsonl of the deployed policy


def _stage_file(run: Path, stage: str, name: str) -> Path | None:
    link = run / "stages" / stage
    if not (link.is_symlink() or link.exists()):
        return None
    f = link / name
    if not f.exists():
        raise DeployError(f"{f}: missing (stage link {link} -> {link.resolve()}); was the cache cleaned? "
                          "rerun the pipeline for this run")
    return f


def open_run(run_dir: str | Path, policy: str = "auto") -> RunFolder:
    """Validate a finished run folder and find its policies, demos and evaluation log."""
    from omegaconf import OmegaConf

    run = Path(run_dir)
    if not run.exists():
        raise DeployError(f"{run}: run folder not found (give run_dir=<a finished run, e.g. "
                          "multirun/mujoco/walker_stand/method=sqil,seed=0>)")
    if not run.is_dir():
        raise DeployError(f"{run}: not a folder")
    cfg_file = run / ".hydra" / "config.yaml"
    if not cfg_file.exists():
        raise DeployError(f"{cfg_file}: missing; {run} is not a run folder written by python -m sqil_exp")
    if not (run / "stages").is_dir():
        raise DeployError(f"{run / 'stages'}: missing; the run did not finish (no stage links)")
    cfg = OmegaConf.load(cfg_file)
    fp = _stage_file(run, "fp", "policy.pt")
    demos_dir = run / "stages" / "demos" / "demos"        # LIBERO: a folder of task files
    demos = demos_dir if demos_dir.is_dir() else _stage_file(run, "demos", "demos.hdf5")
    if fp is None or demos is None:
        raise DeployError(f"{run / 'stages'}: needs the fp and demos stages (found: "
                          f"{sorted(p.name for p in (run / 'stages').iterdir())})")
    order = {"auto": ("finetune", "quantize"), "finetune": ("finetune",), "quantize": ("quantize",)}[policy]
    q_policy = q_stage = None
    for stage in order:
        q_policy = _stage_file(run, stage, "policy.pt")
        if q_policy is not None:
            q_stage = stage
            break
    # the evaluation of that policy: "evaluate" is the run's final policy's, "evaluate_quantize" PTQ's
    final = "finetune" if (run / "stages" / "finetune").exists() else "quantize"
    ev = "evaluate" if q_stage == final else f"evaluate_{q_stage}"
    episodes = _stage_file(run, ev, "episodes.jsonl") if q_stage and (run / "stages" / ev).exists() else None
    return RunFolder(run, cfg, fp, q_policy, q_stage, demos, episodes)


# ---------------------------------------------------------------- an ORT session as a policy
class OrtPolicy:
    """``.act(obs) -> action`` over an ONNX Runtime session, so ``sqil_exp.evaluate.rollout`` runs it."""

    def __init__(self, model, threads: int = 1, optimize: bool = True):
        from .onnx_export import ort_session

        from .onnx_export import input_types

        self.session = ort_session(model, threads=threads, optimize=optimize)
        self.types = input_types(self.session)
        self.output = self.session.get_outputs()[0].name

    def act(self, obs):
        """``obs``: a batch (tensor or array, or a dict of them by key), as ``policy.act`` takes it."""
        import torch

        from .onnx_export import feeds

        return torch.from_numpy(self.session.run([self.output], feeds(self.types, obs))[0])


# ---------------------------------------------------------------- checks
def action_diff(got: np.ndarray, ref: np.ndarray, tol: float) -> dict:
    d = np.abs(got.astype(np.float64) - ref.astype(np.float64)).reshape(len(ref), -1)
    per_state = d.max(1)
    return {"max_abs": float(d.max()), "mean_abs": float(d.mean()), "median_state_max": float(np.median(per_state)),
            "frac_states_over_tol": float((per_state > tol).mean()), "states": int(len(ref))}


def batch_size_for(sess, policy, states) -> int:
    """256 if the exported graph takes any batch size, 1 if tracing baked the example's batch in
    (e.g. ``torch.arange(len(x))`` in a forward becomes a constant): checked on a batch of 3."""
    from ..obs import batched_act, take
    from .onnx_export import feeds, input_types

    probe = take(states, slice(0, 3))
    try:
        got = sess.run(None, feeds(input_types(sess), probe))[0]
    except Exception:   # noqa: BLE001 - any shape error means a fixed batch
        return 1
    want = batched_act(policy, probe).numpy()
    if got.shape != want.shape or np.abs(got - want).max() > 1e-2 * (1 + np.abs(want).max()):
        return 1
    return 256


def code_flips(policy, sess_model, layers: list[dict], states, threads: int, deployed_actions: np.ndarray,
               batch: int = 256) -> dict:
    """Compare each quantized layer's input codes in torch and in the deployed ORT graph.

    The ORT side exposes each layer's QuantizeLinear output as an extra graph output; the check
    says whether that session's actions are still those of the deployed one (extra outputs can
    change which fusions ORT applies)."""
    import onnx
    import torch
    from onnx import TensorProto, helper

    from ..obs import batched_act
    from ..quant.fake import QuantLinear
    from .onnx_export import ort_session, run_batched

    with_act = [l for l in layers if l["act_tensor"]]
    model = onnx.ModelProto()
    model.CopyFrom(sess_model)
    seen = {o.name for o in model.graph.output}
    for l in with_act:
        if l["act_tensor"] not in seen:
            elem = TensorProto.UINT8 if l["act_container"] == "uint8" else TensorProto.INT8
            model.graph.output.append(helper.make_tensor_value_info(l["act_tensor"], elem, None))
            seen.add(l["act_tensor"])
    sess = ort_session(model, threads=threads)
    names = list(dict.fromkeys([sess.get_outputs()[0].name] + [l["act_tensor"] for l in with_act]))
    by_name = dict(zip(names, run_batched(sess, states, batch=batch, outputs=names)))
    same = bool(np.array_equal(by_name[names[0]], deployed_actions))

    modules = {n: m for n, m in policy.named_modules() if isinstance(m, QuantLinear)}
    seen_x: dict[str, list] = {l["layer"]: [] for l in with_act}
    hooks = [modules[l["layer"]].register_forward_pre_hook(
        lambda m, a, n=l["layer"]: seen_x[n].append(a[0].detach())) for l in with_act]
    try:
        batched_act(policy, states, batch)
    finally:
        for h in hooks:
            h.remove()
    per_layer = []
    n_states = len(deployed_actions)
    any_flip = np.zeros(n_states, bool)
    for l in with_act:
        m = modules[l["layer"]]
        with torch.no_grad():
            x = torch.cat(seen_x[l["layer"]])
            t_codes = torch.round(m.aq(x) / m.aq.step).numpy().astype(np.int64)
            ratio = (x / m.aq.step).numpy().astype(np.float64)
        o_codes = by_name[l["act_tensor"]].astype(np.int64) - l["act_zero_point"]
        if o_codes.shape != t_codes.shape:      # e.g. a layer called on a reshaped batch: compare flat
            o_codes, t_codes, ratio = o_codes.reshape(-1), t_codes.reshape(-1), ratio.reshape(-1)
        diff = o_codes != t_codes
        flips = diff.reshape(n_states, -1) if diff.size % n_states == 0 else diff.reshape(1, -1)
        if flips.shape[0] == n_states:
            any_flip |= flips.any(1)
        tie_dist = np.abs((ratio - np.floor(ratio)) - 0.5)[diff]   # distance of x/s to a rounding boundary
        per_layer.append({
            "layer": l["layer"], "elements": int(diff.size), "codes_differing": int(diff.sum()),
            "frac_states_with_a_flip": float(flips.any(1).mean()),
            "max_code_diff": int(np.abs(o_codes - t_codes).max()) if diff.size else 0,
            "max_dist_to_rounding_boundary_of_flips": float(tie_dist.max()) if tie_dist.size else None,
        })
    return {"same_actions_as_deployed_session": same, "frac_states_with_any_flip": float(any_flip.mean()),
            "layers": per_layer}


class Jitter:
    """A policy whose actions get uniform noise of size ``eps``: how much closed-loop returns move
    under action differences as small as the deployed model's, with no quantization involved."""

    def __init__(self, policy, eps: float, seed: int = 0):
        import torch

        self.policy, self.eps = policy, eps
        self.gen = torch.Generator().manual_seed(seed)

    def act(self, obs):
        import torch

        a = self.policy.act(obs)
        return a + (torch.rand(a.shape, generator=self.gen, dtype=a.dtype) * 2 - 1) * self.eps


def rollout_jobs(run_cfg, n: int) -> list[dict]:
    """``n`` episodes as the run's evaluation lays them out (its conditions, env seeds and LIBERO
    initial states: evaluation seed 0), taken condition by condition in turn to cover them all."""
    from types import SimpleNamespace

    from ..domains import conditions
    from ..evaluate import episode_jobs

    conds = conditions(run_cfg.env)
    per_cond = SimpleNamespace(seed=int(run_cfg.eval.seed), seeds=1, episodes=-(-n // len(conds)), videos=0)
    jobs = episode_jobs(per_cond, conds)
    jobs.sort(key=lambda j: (j["episode"], conds.index(j.get("condition"))))
    return jobs[:n]


def play(policies: dict[str, Any], run_cfg, jobs: list[dict]) -> dict[str, list[dict]]:
    """Each job's episode once per policy (same condition, env seed and initial state)."""
    from tqdm import tqdm

    from ..domains import reset_options
    from ..evaluate import EnvCache, rollout

    envs = EnvCache(run_cfg.env, run_cfg.eval)
    out: dict[str, list[dict]] = {name: [] for name in policies}
    bar = tqdm(total=len(policies) * len(jobs), desc="deploy rollouts", unit="ep", leave=False)
    try:
        for job in jobs:
            env = envs(job.get("condition"))
            for name, pol in policies.items():
                bar.set_postfix_str(name)
                t0 = time.perf_counter()
                r = rollout(pol, env, job["env_seed"], reset_options(run_cfg.env, job))
                out[name].append({**job, **r, "seconds": round(time.perf_counter() - t0, 3)})
                bar.update()
    finally:
        bar.close()
        envs.close()
    return out


def lockstep(ref, cand, run_cfg, jobs: list[dict], tol: float) -> dict:
    """Drive the env with ``ref`` and evaluate ``cand`` on every state ref visits: the action check
    on the reference's own closed-loop states (off the demo distribution)."""
    import torch
    from tqdm import tqdm

    from ..domains import reset_options
    from ..evaluate import EnvCache
    from ..obs import batch_of_one

    envs = EnvCache(run_cfg.env, run_cfg.eval)
    per = []
    try:
        for job in tqdm(jobs, desc="deploy lockstep", unit="ep", leave=False):
            env = envs(job.get("condition"))
            obs, _ = env.reset(seed=job["env_seed"], options=reset_options(run_cfg.env, job))
            done, t, worst, over, first = False, 0, 0.0, 0, None
            with torch.no_grad():
                while not done:
                    o = batch_of_one(obs)
                    a = ref.act(o)[0].numpy()
                    d = float(np.abs(cand.act(o)[0].numpy().astype(np.float64) - a).max())
                    worst = max(worst, d)
                    if d > tol:
                        over += 1
                        first = t if first is None else first
                    obs, _, term, trunc, _ = env.step(a)
                    done, t = term or trunc, t + 1
            per.append({**job, "steps": t, "max_abs": worst, "steps_over_tol": over, "first_step_over_tol": first})
    finally:
        envs.close()
    return {"episodes": per, "max_abs": max(p["max_abs"] for p in per),
            "frac_steps_over_tol": sum(p["steps_over_tol"] for p in per) / sum(p["steps"] for p in per)}


def _episode_key(r: dict) -> tuple:
    return r.get("condition"), r["episode"]


def rollout_check(cfg: "DeployConfig", run: "RunFolder", ref, ref_label: str, deployed, deployed_label: str,
                  noise_control: bool = True) -> dict:
    """Paired simulator episodes of the deployed model and its reference (``cfg.rollout`` of the
    run's own evaluation episodes), the deployed model's actions on the reference's trajectories,
    and (``noise_control``) the reference under uniform action noise as large as that difference."""
    jobs = rollout_jobs(run.cfg, cfg.rollout)
    eps = play({ref_label: ref, deployed_label: deployed}, run.cfg, jobs)
    pairs = list(zip(eps[ref_label], eps[deployed_label]))
    ro = {"episodes": [{k: j[k] for k in ("condition", "episode", "env_seed") if k in j} for j in jobs],
          ref_label: _summary(eps[ref_label]), deployed_label: _summary(eps[deployed_label]),
          "episodes_with_equal_return": int(sum(abs(a["return"] - b["return"]) < 1e-9 for a, b in pairs)),
          "max_abs_return_diff": float(max(abs(a["return"] - b["return"]) for a, b in pairs))}
    if run.episodes is not None:      # the evaluate stage's own episodes of the same policy
        logged = {}
        for line in run.episodes.read_text().splitlines():
            r = json.loads(line)
            if r.get("eval_seed", 0) == 0:
                logged.setdefault(_episode_key(r), r["return"])
        same = [e for e in eps[ref_label] if _episode_key(e) in logged]
        ro["evaluate_stage_returns_same_episodes"] = [round(float(logged[_episode_key(e)]), 3) for e in same]
        ro["torch_rollouts_match_evaluate_stage"] = bool(same) and all(
            abs(logged[_episode_key(e)] - e["return"]) < 1e-6 for e in same)
    ro["on_reference_trajectory"] = lockstep(ref, deployed, run.cfg, jobs, cfg.tol)
    if noise_control:   # float-level action noise alone, no quantization
        eps_j = max(ro["on_reference_trajectory"]["max_abs"], 1e-7)
        jit = play({"jittered": Jitter(ref, eps_j)}, run.cfg, jobs)["jittered"]
        ro[f"{ref_label}_with_action_noise"] = {
            "noise": eps_j, **_summary(jit),
            "max_abs_return_diff_to_reference": float(max(abs(a["return"] - b["return"])
                                                          for a, b in zip(eps[ref_label], jit)))}
    return ro


def _summary(eps: list[dict]) -> dict:
    rets = np.array([e["return"] for e in eps])
    out = {"episodes": len(eps), "return_mean": float(rets.mean()), "return_std": float(rets.std()),
           "returns": [round(float(r), 3) for r in rets]}
    if eps and all("success" in e for e in eps):
        out["success_rate"] = float(np.mean([e["success"] for e in eps]))
    return out


# ---------------------------------------------------------------- the whole thing
def is_vla_run(run: RunFolder) -> bool:
    """The run's policy is a CompactVLA (by its config, else by loading its FP policy)."""
    import torch
    from omegaconf import OmegaConf

    if str(OmegaConf.select(run.cfg, "policy.kind", default="")) == "vla":
        return True
    from ..policies.vla import CompactVLA

    return isinstance(torch.load(run.fp_policy, weights_only=False), CompactVLA)


def _versions() -> dict:
    import onnx
    import onnxruntime
    import torch

    return {"torch": torch.__version__, "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__,
            "python": platform.python_version(), "machine": platform.machine(),
            "u8s8_saturating_cpu": cpu_u8s8_saturates()}


def deploy(cfg: DeployConfig) -> dict:
    import onnx
    import torch

    from ..demos import load_demos
    from ..obs import batched_act, take, to_tensor
    from .onnx_export import (export_qdq, kernel_report, ort_session, run_batched, static_ptq, torch_to_onnx)

    cfg.check()
    run = open_run(cfg.run_dir, cfg.policy)
    if is_vla_run(run):
        from .vla_export import deploy_vla

        return deploy_vla(cfg, run)
    if cfg.mode == "learned" and run.q_policy is None:
        raise DeployError(f"{run.path}: no quantized policy (stages finetune / quantize); method="
                          f"{run.cfg.method.name} is full precision: use mode=static_ptq to quantize it with ORT")
    out = Path(cfg.out) if cfg.out else run.path / "deploy"
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    t_start = time.time()

    d = load_demos(run.demos)
    rng = np.random.default_rng(cfg.seed)
    order = rng.permutation(len(d))
    calib_idx = np.sort(order[:cfg.calib_states])
    rest = order[cfg.calib_states:]
    overlap = len(rest) < cfg.check_states
    check_idx = np.sort(order[:cfg.check_states] if overlap else rest[:cfg.check_states])
    calib, states = take(d.obs, calib_idx), take(d.obs, check_idx)
    example = to_tensor(take(states, slice(0, 1)))

    fp = torch.load(run.fp_policy, weights_only=False).eval()
    q = torch.load(run.q_policy, weights_only=False).eval() if run.q_policy else None
    files: dict[str, str] = {}

    def save(model: onnx.ModelProto, name: str) -> Path:
        path = out / name
        onnx.save(model, path)
        files[name] = str(path)
        return path

    fp32_path = save(torch_to_onnx(fp, example), "fp32.onnx")
    fp_actions = batched_act(fp, states).numpy()
    q_actions = batched_act(q, states).numpy() if q is not None else None
    bs = batch_size_for(ort_session(fp32_path, cfg.threads), fp, states)
    entry: dict[str, Any] = {"mode": cfg.mode, "run_dir": str(run.path), "config": asdict(cfg),
                             "method": str(run.cfg.method.name), "env": str(run.cfg.env.name),
                             "quantizer": {"weight_bits": int(run.cfg.quantizer.weight_bits),
                                           "act_bits": run.cfg.quantizer.act_bits,
                                           "granularity": str(run.cfg.quantizer.granularity)},
                             "fake_quant_policy": str(run.q_policy) if run.q_policy else None,
                             "fp_policy": str(run.fp_policy), "demos": str(run.demos),
                             "check_states": int(len(check_idx)), "calib_states": int(len(calib_idx)),
                             "check_states_overlap_calibration": bool(overlap), "tol": cfg.tol,
                             "dynamic_batch": bs > 1,
                             "versions": _versions()}
    if q is not None:
        fq = save(torch_to_onnx(q, example), "fakequant_fp32.onnx")
        fq_actions = run_batched(ort_session(fq, cfg.threads), states, bs)[0]

    if cfg.mode == "learned":
        model, info = export_qdq(q, example, calib=calib, opts=cfg.qdq_options(), calib_batch=min(bs, 64))
        name, reference, ref_name = "int8_learned.onnx", q_actions, "torch fake-quant policy"
        entry["export"] = {"options": asdict(cfg.qdq_options()), **info}
    else:
        model, info = static_ptq(torch_to_onnx(fp, example), calib, cfg.per_channel, cfg.reduce_range,
                                 batch=min(bs, 64))
        name, reference, ref_name = "int8_static_ptq.onnx", fp_actions, "torch FP policy"
        entry["export"] = {"quantize_static": info}
    path = save(model, name)
    opt_path = out / name.replace(".onnx", ".optimized.onnx")
    sess = ort_session(path, cfg.threads, optimized_path=opt_path)
    files[opt_path.name] = str(opt_path)
    layer_names = [l["layer"] for l in info.get("layers", [])]
    entry["kernels"] = kernel_report(opt_path, layer_names)
    entry["integer_kernels_run"] = bool(entry["kernels"]["integer_kernels"]) and not entry["kernels"]["layers_left_float"]
    int8_actions = run_batched(sess, states, bs)[0]
    noopt_actions = run_batched(ort_session(path, cfg.threads, optimize=False), states, bs)[0]

    checks = {"reference": ref_name,
              "int8_ort_vs_reference": action_diff(int8_actions, reference, cfg.tol),
              "int8_ort_unoptimized_vs_reference": action_diff(noopt_actions, reference, cfg.tol),
              "int8_ort_vs_unoptimized": action_diff(int8_actions, noopt_actions, cfg.tol),
              "int8_ort_vs_fp_policy": action_diff(int8_actions, fp_actions, cfg.tol)}
    if q is not None:
        checks["fakequant_onnx_vs_torch_fakequant"] = action_diff(fq_actions, q_actions, cfg.tol)
        checks["torch_fakequant_vs_fp_policy"] = action_diff(q_actions, fp_actions, cfg.tol)
        if cfg.mode == "static_ptq":
            checks["int8_ort_vs_torch_fakequant"] = action_diff(int8_actions, q_actions, cfg.tol)
    if cfg.mode == "learned":
        checks["code_flips"] = code_flips(q, model, info["layers"], states, cfg.threads, int8_actions, bs)
    entry["action_check"] = checks
    entry["action_check"]["explanation"] = explain(entry)

    if cfg.rollout:
        ref_policy = q if cfg.mode == "learned" else fp
        ref_label = "torch_fakequant" if cfg.mode == "learned" else "torch_fp"
        entry["rollout"] = rollout_check(cfg, run, ref_policy, ref_label, OrtPolicy(path, cfg.threads), "int8_ort",
                                         noise_control=cfg.mode == "learned")
    entry["files"] = {k: {"path": v, "bytes": Path(v).stat().st_size} for k, v in files.items()}
    entry["seconds"] = round(time.time() - t_start, 2)

    check_file = out / "check.json"
    allc = json.loads(check_file.read_text()) if check_file.exists() else {}
    allc[cfg.mode] = entry
    check_file.write_text(json.dumps(allc, indent=2))
    return entry


def explain(entry: dict) -> str:
    """The residual in words, from the numbers just measured."""
    c = entry["action_check"]
    tol = entry["tol"]
    parts = []
    un = c["int8_ort_unoptimized_vs_reference"]
    ke = c["int8_ort_vs_unoptimized"]
    if entry["mode"] == "learned":
        parts.append(f"The exported graph evaluated op by op (ORT, optimizations off) is within "
                     f"{un['max_abs']:.2g} of the torch fake-quant policy (max |diff|); ORT's optimized integer "
                     f"kernels move it by at most {ke['max_abs']:.2g} more.")
        fl = c.get("code_flips")
        if fl:
            n = fl["frac_states_with_any_flip"]
            parts.append(f"{100 * n:.2f}% of the check states have at least one activation code that differs "
                         "between torch and the deployed graph.")
            first = next((l for l in fl["layers"] if l["codes_differing"]), None)
            if first is not None:    # later layers inherit its flips: one code step changes their inputs
                parts.append(f"The first layer with a flipped code is {first['layer']} ({first['codes_differing']} "
                             f"of {first['elements']} codes), each with x/step within "
                             f"{first['max_dist_to_rounding_boundary_of_flips']:.2g} of a rounding boundary: a "
                             "near-tie that the two float computations of its input round to neighbouring codes; "
                             "the layers after it inherit the difference.")
        layers = entry["export"]["layers"]
        if any(l["output"] in ("aligned", "calibrated") for l in layers):
            parts.append("Some conv outputs are requantized to 8 bits for QLinearConv (output 'aligned' or "
                         "'calibrated' in export.layers): a residual of the export, not of the run.")
        if entry["export"]["options"].get("conv") == "qlinear" and any(l["kind"] == "conv" and l["act_bits"]
                                                                        for l in layers):
            parts.append("Conv biases are int32 on the accumulator grid s_x*s_w/m (QLinearConv's format): "
                         "a rounding of at most half that grid per output (conv=integer keeps them float).")
    else:
        parts.append(f"quantize_static re-quantizes the FP policy with its own 8-bit ranges; the differences "
                     f"to the FP policy are quantization error (max {c['int8_ort_vs_reference']['max_abs']:.2g}), "
                     "not export error.")
    r = c["int8_ort_vs_reference"]
    parts.append(f"Tolerance {tol:g}: {100 * r['frac_states_over_tol']:.2f}% of {r['states']} states exceed it "
                 f"(max {r['max_abs']:.3g}, mean {r['mean_abs']:.3g}).")
    return " ".join(parts)


def parse(argv: list[str]) -> DeployConfig:
    from omegaconf import OmegaConf

    bad = [a for a in argv if "=" not in a]
    if bad:
        raise DeployError(f"arguments are key=value (e.g. run_dir=...), got {bad}")
    base = OmegaConf.structured(DeployConfig)
    try:
        merged = OmegaConf.merge(base, OmegaConf.from_dotlist(argv))
    except Exception as e:   # unknown key or wrong type: OmegaConf's message names it
        raise DeployError(str(e).splitlines()[0]) from e
    return DeployConfig(**OmegaConf.to_container(merged))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in ("-h", "--help"):
        print(__doc__)
        print("keys (defaults):")
        for k, v in asdict(DeployConfig()).items():
            print(f"  {k}={v}")
        return 0
    try:
        cfg = parse(argv)
        entry = deploy(cfg)
    except DeployError as e:
        print(f"sqil_exp.deploy: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(_printable(entry), indent=2))
    return 0


def _printable(entry: dict) -> dict:
    if entry.get("policy_kind") == "CompactVLA":
        c = entry["action_check"]
        return {k: entry[k] for k in ("mode", "run_dir", "method", "env", "quantizer", "bytes", "seconds")} | {
            "action_check": {k: v for k, v in c.items() if isinstance(v, dict)}}
    keep = ("mode", "run_dir", "method", "env", "quantizer", "integer_kernels_run", "rollout", "seconds")
    out = {k: entry[k] for k in keep if k in entry}
    out["kernels"] = entry["kernels"]["integer_kernels"]
    out["layers_left_float"] = entry["kernels"]["layers_left_float"]
    c = entry["action_check"]
    out["action_check"] = {k: v for k, v in c.items() if k not in ("code_flips",)}
    if "code_flips" in c:
        out["action_check"]["frac_states_with_any_code_flip"] = c["code_flips"]["frac_states_with_any_flip"]
    out["files"] = {k: v["bytes"] for k, v in entry["files"].items()}
    return out

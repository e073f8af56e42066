"""What every exporter of ``python -m sqil_exp.deploy`` shares, and the registry that picks one.

- :class:`DeployConfig`: the command's options;
- :func:`open_run` / :func:`load_policies`: a finished run folder, its config and policies;
- :class:`Job`: one deploy call as an exporter gets it (options, run, policies loaded once, its
  output folder, when it began), :func:`demo_states` (which demo states are checked / calibrate),
  :func:`versions`, :meth:`Job.write_check` (``check.json``, one entry per mode);
- :func:`rollout_check`: paired simulator episodes of the deployed model and its reference, the
  deployed model's actions along the reference's trajectories, and an action-noise control;
- the registry: an exporter is a :class:`Exporter` subclass registered with
  ``@register_exporter("<kind>")``; :func:`exporter_for` picks it by the policy's ``export_kind``
  (the kinds: :mod:`.onnx_int8`, :mod:`.vla_ort`).

This module imports no exporter; the exporters import it.
"""
from __future__ import annotations

from abc import ABC, abstractmethod

import json
import platform
import time
from dataclasses import dataclass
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


def load_policies(run: RunFolder) -> tuple[Any, Any]:
    """(the FP policy, the fake-quant policy or None), in eval mode."""
    from ..checkpoint import load_policy

    fp = load_policy(run.fp_policy).eval()
    q = load_policy(run.q_policy).eval() if run.q_policy else None
    return fp, q


# ---------------------------------------------------------------- one deploy call
@dataclass
class Job:
    """One ``python -m sqil_exp.deploy`` call as an exporter gets it."""

    cfg: DeployConfig
    run: RunFolder
    fp: Any                     # the FP policy
    q: Any                      # the fake-quant policy (None: the run has none)
    started: float              # time.time() at the start; the entry's "seconds" count from here

    def out_dir(self) -> Path:
        """``cfg.out`` (default ``<run>/deploy``), created; torch set to ``cfg.threads`` threads."""
        import torch

        out = Path(self.cfg.out) if self.cfg.out else self.run.path / "deploy"
        out.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(self.cfg.threads)
        return out

    def seconds(self) -> float:
        return round(time.time() - self.started, 2)

    def write_check(self, out: Path, entry: dict) -> None:
        """``entry`` as ``check.json``'s entry for this mode; the other modes' entries are kept."""
        check_file = out / "check.json"
        allc = json.loads(check_file.read_text()) if check_file.exists() else {}
        allc[self.cfg.mode] = entry
        check_file.write_text(json.dumps(allc, indent=2, default=str))


def split_states(n: int, seed: int, check: int, calib: int = 0) -> tuple[np.ndarray, np.ndarray, bool]:
    """(calibration indices, check indices, whether they overlap) of ``n`` states, drawn with ``seed``:
    the first ``calib`` of a permutation calibrate; the check states are the next ``check``, or the
    first ``check`` when fewer remain."""
    order = np.random.default_rng(seed).permutation(n)
    calib_idx = np.sort(order[:calib])
    rest = order[calib:]
    overlap = len(rest) < check
    check_idx = np.sort(order[:check] if overlap else rest[:check])
    return calib_idx, check_idx, overlap


def demo_states(job: Job, calib: int = 0) -> tuple[Any, np.ndarray, np.ndarray, bool]:
    """The run's demos and :func:`split_states` of them (``cfg.check_states``, ``cfg.seed``)."""
    from ..demos import load_demos

    d = load_demos(job.run.demos)
    return (d, *split_states(len(d), job.cfg.seed, job.cfg.check_states, calib))


def versions() -> dict:
    import onnx
    import onnxruntime
    import torch

    return {"torch": torch.__version__, "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__,
            "python": platform.python_version(), "machine": platform.machine(),
            "u8s8_saturating_cpu": cpu_u8s8_saturates()}


# ---------------------------------------------------------------- the registry
DEFAULT_EXPORT_KIND = "onnx_int8"     # a policy class without ``export_kind``: the QDQ export of its LSQ layers


class Exporter(ABC):
    """One export kind: ``export(job)`` writes the files and ``check.json`` and returns the entry;
    ``printable(entry)`` is the part of it the command prints."""

    kind: str = ""

    @abstractmethod
    def export(self, job: Job) -> dict:
        """Write the files and ``check.json`` into the job's folder; return the entry."""

    def printable(self, entry: dict) -> dict:
        return entry


class WeightOnlyExporter(Exporter):
    """What the weight-only exporters (token VLA, flow policy) share: the paired simulator episodes of the
    deployed runner and the torch quantized policy, the entry's time, ``check.json``, the printed part."""

    def finish(self, job: "Job", out: Path, entry: dict, q, deployed, label: str) -> dict:
        if job.cfg.rollout:
            entry["rollout"] = rollout_check(job, q, "torch_quantized", deployed, label, noise_control=False)
        entry["seconds"] = job.seconds()
        job.write_check(out, entry)
        return entry

    def printable(self, entry: dict) -> dict:
        c = entry["action_check"]
        return {k: entry[k] for k in ("mode", "run_dir", "method", "env", "quantizer", "bytes", "seconds")} | {
            "action_check": {k: v for k, v in c.items() if isinstance(v, dict)}}


EXPORTERS: dict[str, type[Exporter]] = {}


def register_exporter(kind: str):
    """Class decorator: ``@register_exporter("onnx_int8") class OnnxInt8(Exporter): ...``."""
    def add(cls: type[Exporter]) -> type[Exporter]:
        if kind in EXPORTERS and EXPORTERS[kind] is not cls:
            raise ValueError(f"exporter {kind!r} registered twice ({EXPORTERS[kind].__name__}, {cls.__name__})")
        cls.kind = kind
        EXPORTERS[kind] = cls
        return cls
    return add


def export_kind(policy) -> str:
    """The policy's ``export_kind`` (a class attribute, so policies pickled before it existed have it too)."""
    return str(getattr(policy, "export_kind", DEFAULT_EXPORT_KIND))


def exporter_for(policy) -> Exporter:
    kind = export_kind(policy)
    if kind not in EXPORTERS:
        raise DeployError(f"{type(policy).__name__}: export_kind {kind!r} has no exporter "
                          f"(registered: {', '.join(sorted(EXPORTERS))})")
    return EXPORTERS[kind]()


# ---------------------------------------------------------------- rollouts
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


class Lockstep:
    """Acts as ``ref`` and measures ``cand`` on every state ``ref`` visits (``evaluate.rollout``
    drives the env with it): per step, max |cand - ref| over the action."""

    def __init__(self, ref, cand, tol: float):
        self.ref, self.cand, self.tol = ref, cand, tol
        self.steps, self.worst, self.over, self.first = 0, 0.0, 0, None

    def act(self, obs):
        a = self.ref.act(obs)
        d = float(np.abs(self.cand.act(obs)[0].numpy().astype(np.float64) - a[0].numpy()).max())
        self.worst = max(self.worst, d)
        if d > self.tol:
            self.over += 1
            self.first = self.steps if self.first is None else self.first
        self.steps += 1
        return a


def lockstep(ref, cand, run_cfg, jobs: list[dict], tol: float) -> dict:
    """Drive the env with ``ref`` and evaluate ``cand`` on every state ref visits: the action check
    on the reference's own closed-loop states (off the demo distribution)."""
    from tqdm import tqdm

    from ..domains import reset_options
    from ..evaluate import EnvCache, rollout

    envs = EnvCache(run_cfg.env, run_cfg.eval)
    per = []
    try:
        for job in tqdm(jobs, desc="deploy lockstep", unit="ep", leave=False):
            env = envs(job.get("condition"))
            pair = Lockstep(ref, cand, tol)
            rollout(pair, env, job["env_seed"], reset_options(run_cfg.env, job))
            per.append({**job, "steps": pair.steps, "max_abs": pair.worst, "steps_over_tol": pair.over,
                        "first_step_over_tol": pair.first})
    finally:
        envs.close()
    return {"episodes": per, "max_abs": max(p["max_abs"] for p in per),
            "frac_steps_over_tol": sum(p["steps_over_tol"] for p in per) / sum(p["steps"] for p in per)}


def summary(eps: list[dict]) -> dict:
    """``evaluate.summarize``'s episode count, return mean / std and success rate, and the returns.

    Deploy's episodes have no "ok" (a crashed episode raises here instead of counting as a
    failure), and its entry keeps only those statistics, plus each return."""
    from ..evaluate import summarize

    s = summarize([{**e, "ok": True} for e in eps])
    out = {k: s[k] for k in ("episodes", "return_mean", "return_std")}
    out["returns"] = [round(float(e["return"]), 3) for e in eps]
    if "success_rate" in s:
        out["success_rate"] = s["success_rate"]
    return out


def _episode_key(r: dict) -> tuple:
    return r.get("condition"), r["episode"]


def rollout_check(job: Job, ref, ref_label: str, deployed, deployed_label: str, noise_control: bool = True) -> dict:
    """Paired simulator episodes of the deployed model and its reference (``cfg.rollout`` of the
    run's own evaluation episodes), the deployed model's actions on the reference's trajectories,
    and (``noise_control``) the reference under uniform action noise as large as that difference."""
    cfg, run = job.cfg, job.run
    jobs = rollout_jobs(run.cfg, cfg.rollout)
    eps = play({ref_label: ref, deployed_label: deployed}, run.cfg, jobs)
    pairs = list(zip(eps[ref_label], eps[deployed_label]))
    ro = {"episodes": [{k: j[k] for k in ("condition", "episode", "env_seed") if k in j} for j in jobs],
          ref_label: summary(eps[ref_label]), deployed_label: summary(eps[deployed_label]),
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
            "noise": eps_j, **summary(jit),
            "max_abs_return_diff_to_reference": float(max(abs(a["return"] - b["return"])
                                                          for a, b in zip(eps[ref_label], jit)))}
    return ro

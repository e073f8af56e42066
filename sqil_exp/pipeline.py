"""The data path: expert -> demos -> FP -> SIS -> PTQ -> fine-tune -> evaluate.

Each stage is a function of the typed config and of its inputs' stages; its output is a cached,
content-addressed folder (see :mod:`sqil_exp.cache`), so runs that share a stage compute it once.
:func:`run` chains them for one config and writes the run folder; it returns the metrics.
"""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path


from .cache import Budget, Cache, PlanCache, Stage
from .config import STAGES, Config
from .provenance import loaded_commit

log = logging.getLogger("sqil_exp")
loaded_commit()     # the code being imported now is the code every run of this process runs


# ---------------------------------------------------------------- stages
def expert(cache: Cache, cfg: Config) -> Stage:
    from .domains import expert_of, train_expert

    def compute(out: Path) -> dict:
        return train_expert(cfg, out)

    # a raised budget continues a shorter expert from its resumable state (e.g. checkpoint and replay buffer)
    state = expert_of(cfg.expert).state
    budget = Budget(("expert.total_steps", "env.expert_steps", "expert.buffer_size"), state=state) \
        if state and hasattr(cfg.expert, "total_steps") else None
    return cache.run("expert", {"env": cfg.env, "expert": cfg.expert}, (), compute, budget=budget)


def demos(cache: Cache, cfg: Config, expert_stage: Stage | None) -> Stage:
    from . import demos as D
    from .domains import record_demos

    if cfg.demos.path is not None:   # user-provided demonstrations: validate, then use them in place
        src = Path(cfg.demos.path).resolve()
        d = D.load_demos(src)
        files = D.demo_files(src)
        name = "demos" if src.is_dir() else "demos.hdf5"

        def link(out: Path) -> dict:
            (out / name).unlink(missing_ok=True)
            (out / name).symlink_to(src)
            return {"episodes": int(d.episode.max() + 1), "steps": len(d), "source": str(src)}

        stamp = [(str(f), f.stat().st_size, f.stat().st_mtime) for f in files]
        key = {"path": str(src), "size": stamp[0][1], "mtime": stamp[0][2]} if len(files) == 1 and not src.is_dir() \
            else {"path": str(src), "files": stamp}
        return cache.run("demos", key, (), link)

    def compute(out: Path) -> dict:
        return record_demos(cfg, expert_stage.path, out)

    return cache.run("demos", {"demos": cfg.demos}, (expert_stage,), compute)


def demo_source(stage: Stage) -> Path:
    """A demos stage's data: one ``demos.hdf5``, or a ``demos/`` folder of task files (LIBERO)."""
    return stage.path / "demos" if (stage.path / "demos").is_dir() else stage.path / "demos.hdf5"


def _budget(train_cfg) -> Budget | None:
    """The step budget a training stage may continue at (see cache.py): only under a constant rate, where the
    longer run is the shorter one trained on. A cosine rate decays to 0 at the budget, so it trains afresh."""
    return Budget(("train.steps",)) if train_cfg.lr_schedule == "constant" else None


def fp_policy(cache: Cache, cfg: Config, demo_stage: Stage) -> Stage:
    from .training import train_fp

    def compute(out: Path) -> dict:
        return train_fp(cfg, demo_source(demo_stage), out)

    return cache.run("fp", {"policy": cfg.policy, "train": cfg.trainer.fp, "seed": cfg.seed}, (demo_stage,), compute,
                     budget=_budget(cfg.trainer.fp))


def saliency(cache: Cache, cfg: Config, demo_stage: Stage, fp_stage: Stage) -> Stage:
    from .saliency import compute_sis_table

    def compute(out: Path) -> dict:
        return compute_sis_table(cfg, demo_source(demo_stage), fp_stage.path, out)

    return cache.run("saliency", {"saliency": cfg.saliency}, (demo_stage, fp_stage), compute)


def quantize(cache: Cache, cfg: Config, demo_stage: Stage, fp_stage: Stage) -> Stage:
    from .quant.stage import ptq

    def compute(out: Path) -> dict:
        return ptq(cfg, demo_source(demo_stage), fp_stage.path, out)

    return cache.run("quantize", {"quantizer": cfg.quantizer}, (demo_stage, fp_stage), compute)


def finetune(cache: Cache, cfg: Config, demo_stage: Stage, fp_stage: Stage, ptq_stage: Stage,
             sis_stage: Stage | None) -> Stage:
    from .training import train_quantized

    inputs = (demo_stage, fp_stage, ptq_stage) + ((sis_stage,) if sis_stage else ())

    def compute(out: Path) -> dict:
        return train_quantized(cfg, demo_source(demo_stage), fp_stage.path, ptq_stage.path,
                               sis_stage.path if sis_stage else None, out)

    return cache.run("finetune", {"objective": cfg.method, "quantizer": cfg.quantizer,
                                  "train": cfg.trainer.finetune, "seed": cfg.seed}, inputs, compute,
                     # visit rounds split the steps by the budget: a longer one is not the shorter one trained on
                     budget=None if cfg.method.visit_rounds else _budget(cfg.trainer.finetune))


def evaluate(cache: Cache, cfg: Config, policy_stage: Stage) -> Stage:
    from .evaluate import evaluate_policy, merge_shards

    def compute(out: Path) -> dict:
        # unsharded: the finished shards' episodes first (eval.shards), so only the missing ones are played
        merged = merge_shards(cache.root, cfg, {policy_stage.name: policy_stage.key}, out) \
            if cfg.eval.shards == 1 else {}
        return {**evaluate_policy(cfg, policy_stage.path, out), **merged}

    # more episodes continue the evaluation of fewer: the episode list is a prefix (same seeds, same states)
    return cache.run("evaluate", {"eval": cfg.eval, "env": cfg.env}, (policy_stage,), compute,
                     budget=Budget(("eval.episodes",), state=("episodes.jsonl",)))


# ---------------------------------------------------------------- the chain
def _needs_saliency(cfg: Config) -> bool:
    m = cfg.method
    return m.finetune and m.distill_weight > 0 and m.weighting in ("sis", "raw_sis")


def chain(cache: Cache, cfg: Config) -> dict[str, Stage]:
    """Every stage ``cfg`` asks for, in the data path's order, each computed unless cached."""
    from .quant.registry import passes_through

    stages: dict[str, Stage | None] = {}
    last = STAGES.index(cfg.stop_after) if cfg.stop_after else len(STAGES) - 1

    def want(name: str) -> bool:
        return STAGES.index(name) <= last

    stages["expert"] = expert(cache, cfg) if cfg.demos.path is None else None
    if want("demos"):
        stages["demos"] = demos(cache, cfg, stages["expert"])
    if want("fp"):
        stages["fp"] = fp_policy(cache, cfg, stages["demos"])
    if want("saliency") and _needs_saliency(cfg):
        stages["saliency"] = saliency(cache, cfg, stages["demos"], stages["fp"])
    if want("quantize") and cfg.method.quantized:
        stages["quantize"] = quantize(cache, cfg, stages["demos"], stages["fp"])
    if want("finetune") and cfg.method.finetune:
        stages["finetune"] = finetune(cache, cfg, stages["demos"], stages["fp"], stages["quantize"],
                                      stages.get("saliency"))
    policy = stages.get("finetune") or stages.get("quantize") or stages.get("fp")
    if want("evaluate"):
        stages["evaluate"] = evaluate(cache, cfg, policy)
        # the same episodes for the policies this one started from, so every row is paired with them
        for ref in ("fp", "quantize"):
            if ref in stages and stages[ref] is not policy and cfg.eval.references:
                same = ref == "quantize" and "evaluate_fp" in stages and passes_through(cfg.quantizer.name)
                stages[f"evaluate_{ref}"] = stages["evaluate_fp"] if same else evaluate(cache, cfg, stages[ref])
    return {k: v for k, v in stages.items() if v is not None}


def plan(cfg: Config) -> dict[str, str]:
    """The stage keys a run of ``cfg`` uses, computing nothing (what ``chain`` would look up)."""
    return {name: st.key for name, st in chain(PlanCache(cfg.cache_dir), cfg).items()}


def run(cfg: Config, run_dir: Path) -> dict:
    """Run the pipeline for one config; write ``run_dir/metrics.json``; return the metrics."""
    import torch

    torch.set_num_threads(cfg.trainer.threads)
    run_dir.mkdir(parents=True, exist_ok=True)
    cache = Cache(cfg.cache_dir)
    stages = chain(cache, cfg)
    _link_stages(run_dir, stages)
    metrics = _metrics(cfg, stages, cache)
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def _link_stages(run_dir: Path, stages: dict[str, Stage]) -> None:
    d = run_dir / "stages"
    d.mkdir(exist_ok=True)
    for name, st in stages.items():
        link = d / name
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(st.path.resolve(), target_is_directory=True)
    (run_dir / "stages.json").write_text(json.dumps({k: {"key": v.key, "path": str(v.path.resolve())}
                                                     for k, v in stages.items()}, indent=2))


def _metrics(cfg: Config, stages: dict[str, Stage], cache: Cache) -> dict:
    q = cfg.quantizer
    m = {
        "task": cfg.env.name, "domain": cfg.env.domain, "method": cfg.method.name, "seed": cfg.seed,
        "quantizer": q.name if cfg.method.quantized else "none",
        "setting": q.setting() if cfg.method.quantized else "none",
        "weight_bits": q.weight_bits if cfg.method.quantized else 32,
        "act_bits": (q.act_bits or 32) if cfg.method.quantized else 32,
        "beta": cfg.method.beta, "p": cfg.method.p, "distance": cfg.method.distance,
        "distill_weight": cfg.method.distill_weight,
        "weighting": cfg.method.weighting, "every_k": cfg.saliency.every_k,
        "perturbation": cfg.saliency.perturbation, "demo_episodes": cfg.demos.episodes, "demo_noise": cfg.demos.noise(), "tag": cfg.tag,
        "cache_hits": cache.hits, "computed": cache.misses, "commit": loaded_commit(),
    }
    for name, st in stages.items():
        meta = st.meta()
        m.update({f"{name}.{k}": v for k, v in meta.items() if k not in ("stage", "key")
                  and isinstance(v, (int, float, str, bool))})
    return m


def _num(x: float) -> str:
    """A return as a person reads it: 872.2, or 0.467 for a success-like return in [0, 1]."""
    return f"{x:.1f}" if abs(x) >= 10 else f"{x:.3f}"


def results_table(metrics: dict) -> str:
    """This run's policy beside the FP (and PTQ) policy on the same evaluation episodes (with the
    success rate where the domain has one)."""
    rows = [("FP", "evaluate_fp"), ("PTQ", "evaluate_quantize"), (metrics["method"].upper(), "evaluate")]
    rate = "evaluate.success_rate" in metrics
    success = f"{'success':>9}" if rate else ""
    lines = [f"{'policy':<8}{'return':>10}{'std':>9}{success}{'episodes':>10}   "
             f"({metrics['task']}, W{metrics['weight_bits']}A{metrics['act_bits']}, seed {metrics['seed']})"]
    for label, key in rows:
        if f"{key}.return_mean" in metrics:
            success = f"{100 * metrics[key + '.success_rate']:>8.1f}%" if rate else ""
            lines.append(f"{label:<8}{_num(metrics[key + '.return_mean']):>10}{_num(metrics[key + '.return_std']):>9}"
                         f"{success}{metrics[key + '.episodes']:>10d}")
    return "\n".join(lines)


def run_from_hydra(hcfg) -> float | None:
    """The ``@hydra.main`` body: type-check, run into Hydra's output dir, print a summary.

    A failed run leaves ``error.txt`` (the traceback) in its folder, which the report lists. In a multirun
    the others go on; a single run exits with the one-line message of a :class:`UserError` (bad input: the
    key or file and the fix) or the traceback of anything else.
    """
    import sys
    import traceback

    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from .config import to_typed
    from .errors import UserError, full_error

    hc = HydraConfig.get()
    run_dir = Path(hc.runtime.output_dir)
    for stale in ("metrics.json", "error.txt"):    # a run folder reused by a resumed sweep: this attempt's only
        (run_dir / stale).unlink(missing_ok=True)
    try:
        cfg = to_typed(hcfg)
        metrics = run(cfg, run_dir)
    except Exception as e:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "error.txt").write_text(traceback.format_exc())
        if hc.mode == RunMode.MULTIRUN:   # one failing run of a sweep must not stop the others
            log.error("run failed (%s: %s), traceback in %s", type(e).__name__, str(e).splitlines()[0] if str(e)
                      else "", run_dir / "error.txt")
            return None
        if isinstance(e, UserError) and not full_error():
            print(f"{type(e).__name__}: {e}", file=sys.stderr, flush=True)
            raise SystemExit(2) from None
        raise
    ret = metrics.get("evaluate.return_mean")
    summary = {k: metrics[k] for k in ("task", "method", "quantizer", "weight_bits", "act_bits", "seed")}
    if ret is not None:
        summary.update({k: float(f"{metrics[f'evaluate.{k}']:.4g}") for k in ("return_mean", "return_std", "success_rate")
                        if f"evaluate.{k}" in metrics}, episodes=metrics["evaluate.episodes"])
    print(json.dumps(summary), flush=True)
    if ret is not None:
        print(results_table(metrics), flush=True)
    log.info("run folder: %s (pid %d)", run_dir, os.getpid())
    return ret

"""Where the quantized policies' action errors fall: on the states SIS marks important, and off them.

    python scripts/salient_error.py RUN [RUN ...] [--p 0.2] [--out reports/NAME] [--plot-episode 0] [--closed-loop N]
                                    [--sis-check S]

The paper's analysis figures ("action discrepancy between the quantized and FP policies" along an
episode, and "timestep-wise state importance") as a table: SQIL weighs the top-p salient states by
beta so that its policy's actions are closest to FP's there. This measures whether they are.

RUN: run folders of one table (e.g. the SQIL and QAT runs of each training seed; a QRD or SQIL run of
each seed carries the saliency stage). Per training seed, on the demo states SIS scored (every
``saliency.every_k``-th frame, the SIS of the FP policy that the fine-tunes were given):
- each policy's action error to FP, ``||a - a_FP||_2`` per state: PTQ (the quantize stage) and each
  run's fine-tuned policy, named by its method;
- salient states: the top ``--p`` of them by SIS (default: the SQIL run's ``method.p``), the rest.

Prints (and with ``--out`` writes ``NAME.csv``, ``NAME_pairs.csv``, ``NAME_phases.csv``, ``NAME.md``, ``NAME.png``):
- per policy, the mean error at salient states, at the others, their ratio, and the rank correlation of
  SIS with the error over the states (Spearman's rho within each seed; all means over seeds);
- per tenth of an episode, the share of its states that are salient and each policy's mean error: whether
  SIS marks the phase where the errors are (a share above ``p`` marks a phase salient);
- paired differences between policies at salient and at other states, the units demo episodes and the
  CI the tables' bootstrap (``sqil_exp.stats.compare``: training seeds, then episodes);
- a plot of one demo episode (``--plot-episode``, the first seed): SIS per scored step above, each
  policy's error below, the salient steps shaded.

These are the demo states the fine-tunes trained on, so the errors are in-sample. ``--closed-loop N``
measures the same on the states the FP policy visits in its first N evaluation episodes of each
condition (the evaluation's env seeds and resets; every ``saliency.every_k``-th state, SIS scored
afresh with the saliency stage's perturbation), which no fine-tune saw: the paper's figure follows
an episode in closed loop.

``--sis-check S`` asks how much of the top-p set is SIS's and how much its perturbation noise's: on the same
states, SIS is scored again from another noise draw (the saliency config's ``samples``) and from S samples
averaged, and each rescoring is compared with the SIS the split used (Spearman's rho; the share of its top-p
states that are also the rescoring's top-p, where chance is p), with the S-sample SIS's salient share per
tenth of an episode beside the phases table (``NAME_sis_check.csv``).
"""
from __future__ import annotations

import argparse
import json
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


ORDER = ["sqil", "qrd", "lppd", "qat", "ptq"]   # a pair reads "first - second" in this order


@dataclass
class SeedData:
    """One training seed: its demo episodes and SIS on the scored states, and each policy's error there."""
    seed: int
    obs: object                              # the scored states (array, or dict of arrays)
    episode: np.ndarray                      # (n,) demo episode of each scored state
    t: np.ndarray                            # (n,) its time index
    sis: np.ndarray                          # (n,)
    errors: dict[str, np.ndarray] = field(default_factory=dict)   # policy -> (n,) ||a - a_FP||
    salient: np.ndarray | None = None        # (n,) bool


def _stage(run: Path, name: str) -> Path | None:
    path = run / "stages" / name
    return path if path.exists() else None


def _demo_file(demos_stage: Path) -> Path:
    return demos_stage / "demos" if (demos_stage / "demos").is_dir() else demos_stage / "demos.hdf5"


def load_runs(runs: list[Path]) -> tuple[dict[int, list[tuple[str, Path]]], dict[int, Path], object, float | None]:
    """Runs by training seed: ``{seed: [(method, run), ...]}``, each seed's saliency stage, one run's config,
    and the SQIL (or QRD) runs' ``method.p``."""
    from omegaconf import OmegaConf

    by_seed: dict[int, list[tuple[str, Path]]] = {}
    sis: dict[int, Path] = {}
    cfg, p = None, None
    for run in runs:
        cfg_file = run / ".hydra" / "config.yaml"
        if not cfg_file.exists():
            raise SystemExit(f"{run}: no .hydra/config.yaml; pass run folders (runs/<name> or a multirun's job folder)")
        c = OmegaConf.load(cfg_file)
        cfg = cfg or c
        seed, method = int(c.seed), str(c.method.name)
        if _stage(run, "saliency") is not None:
            sis.setdefault(seed, _stage(run, "saliency"))
        if method in ("sqil", "qrd") and "p" in c.method and p is None:
            p = float(c.method.p)
        by_seed.setdefault(seed, []).append((method, run))
    missing = sorted(set(by_seed) - set(sis))
    if missing:
        raise SystemExit(f"training seed(s) {missing}: none of their runs has a saliency stage; add the SQIL (or QRD) "
                         "run of each seed")
    return by_seed, sis, cfg, p


def _policies(runs: list[tuple[str, Path]]) -> dict[str, Path]:
    """PTQ (the quantize stage) and each run's fine-tuned policy, by method."""
    out = {"ptq": _stage(runs[0][1], "quantize") / "policy.pt"}
    for method, run in runs:
        if _stage(run, "finetune") is not None:
            out[method] = _stage(run, "finetune") / "policy.pt"
    return out


def demo_states(seed: int, runs: list[tuple[str, Path]], sis_stage: Path):
    """The SIS-scored demo states of one seed: (obs, episode, t, SIS), SIS from its saliency stage."""
    from sqil_exp.demos import load_demos
    from sqil_exp.obs import take

    first = runs[0][1]
    demos = load_demos(_demo_file(_stage(first, "demos")))
    table = np.load(sis_stage / "sis.npz")
    if len(table["scored"]) != len(demos):
        raise SystemExit(f"{sis_stage}: SIS of {len(table['scored'])} states, but the demos of {first} have "
                         f"{len(demos)}; the runs of seed {seed} do not share their demos")
    idx = np.flatnonzero(table["scored"])
    return take(demos.obs, idx), demos.episode[idx], demos.t[idx], table["sis"][idx]


_SCORERS: dict[Path, tuple] = {}   # a run folder -> its FP policy and the saliency stage's perturbation


def _scorer(cfg, first: Path) -> tuple:
    """The FP policy of the run folder ``first`` and the saliency stage's perturbation, loaded once."""
    if first not in _SCORERS:
        from sqil_exp.checkpoint import load_policy
        from sqil_exp.demos import load_demos
        from sqil_exp.domains import obs_spec
        from sqil_exp.saliency import make_perturbation

        fp = load_policy(_stage(first, "fp") / "policy.pt").eval()
        demos = load_demos(_demo_file(_stage(first, "demos")))
        spec = obs_spec(cfg.env, list(demos.obs) if isinstance(demos.obs, dict) else [])
        _SCORERS[first] = fp, make_perturbation(cfg.saliency, demos.obs, spec)
    return _SCORERS[first]


def score_sis(cfg, runs: list[tuple[str, Path]], obs, seed: int, samples: int) -> np.ndarray:
    """SIS of ``obs`` under the runs' FP policy: the saliency stage's perturbation (its noise scale from the
    demos), ``samples`` noise draws a position from a generator seeded with ``seed``."""
    import torch

    from sqil_exp.obs import take, to_tensor
    from sqil_exp.saliency import position_scores

    fp, perturb = _scorer(cfg, runs[0][1])
    gen = torch.Generator().manual_seed(seed)
    n = len(next(iter(obs.values()))) if isinstance(obs, dict) else len(obs)
    sis = np.zeros(n)
    bs = cfg.saliency.batch_states
    for i in range(0, n, bs):
        x = to_tensor(take(obs, np.arange(i, min(i + bs, n))))
        sis[i:i + bs] = position_scores(fp.saliency_output(x, cfg.saliency.score), x, perturb, gen,
                                        samples).mean(1).numpy()
    return sis


def closed_loop_states(cfg, runs: list[tuple[str, Path]], episodes: int):
    """The states the FP policy visits in the first ``episodes`` evaluation episodes of each condition (the
    evaluation's own env seeds and resets), every ``saliency.every_k``-th, with their SIS under FP: the
    saliency stage's perturbation (its noise scale from the demos), scored afresh."""
    from sqil_exp.checkpoint import load_policy
    from sqil_exp.domains import conditions, make_env, reset_options
    from sqil_exp.evaluate import episode_jobs, rollout

    first = runs[0][1]
    fp = load_policy(_stage(first, "fp") / "policy.pt").eval()
    jobs = [j for j in episode_jobs(cfg.eval, conditions(cfg.env)) if j["episode"] - cfg.eval.first_episode < episodes]
    states, episode, t = [], [], []
    for n, job in enumerate(jobs):
        env = make_env(cfg.env, condition=job.get("condition"), eval_cfg=cfg.eval)
        seen: list = []
        rollout(fp, env, job["env_seed"], reset_options(cfg.env, job), visited=seen)
        if hasattr(env, "close"):
            env.close()
        keep = list(range(0, len(seen), cfg.saliency.every_k))
        states += [seen[i] for i in keep]
        episode += [n] * len(keep)
        t += keep
    obs = ({k: np.stack([o[k] for o in states]) for k in states[0]} if isinstance(states[0], dict)
           else np.stack(states).astype(np.float32))
    return obs, np.asarray(episode), np.asarray(t), score_sis(cfg, runs, obs, cfg.saliency.seed, cfg.saliency.samples)


def seed_errors(seed: int, runs: list[tuple[str, Path]], states, p: float) -> SeedData:
    """Each policy's action error to FP on one seed's ``states`` (obs, episode, t, SIS); salient: the top p."""
    import torch

    from sqil_exp.checkpoint import load_policy
    from sqil_exp.obs import batched_act
    from sqil_exp.saliency import top_p_mask

    obs, episode, t, sis = states
    ref = batched_act(load_policy(_stage(runs[0][1], "fp") / "policy.pt").eval(), obs, 256)
    data = SeedData(seed, obs, episode, t, np.asarray(sis, np.float64))
    for name, path in _policies(runs).items():
        with torch.no_grad():
            a = batched_act(load_policy(path).eval(), obs, 256)
        data.errors[name] = (a - ref).norm(dim=-1).numpy().astype(np.float64)
    data.salient, _ = top_p_mask(data.sis, p)
    return data


def summary(data: list[SeedData]) -> tuple["pd.DataFrame", "pd.DataFrame"]:  # noqa: F821
    """Per policy: mean error at salient / other states (mean over seeds); and the paired differences."""
    import pandas as pd

    from sqil_exp.stats import compare

    from scipy.stats import spearmanr

    names = list(dict.fromkeys(n for d in data for n in d.errors))
    rows = []
    for name in names:
        sal = [d.errors[name][d.salient].mean() for d in data if name in d.errors]
        rest = [d.errors[name][~d.salient].mean() for d in data if name in d.errors]
        rho = [spearmanr(d.sis, d.errors[name]).statistic for d in data if name in d.errors]
        rows.append({"policy": name, "seeds": len(sal), "salient_states": int(sum(d.salient.sum() for d in data)),
                     "other_states": int(sum((~d.salient).sum() for d in data)),
                     "error_salient": float(np.mean(sal)), "error_other": float(np.mean(rest)),
                     "ratio": float(np.mean(sal) / max(np.mean(rest), 1e-12)), "sis_error_rho": float(np.mean(rho))})
    order = sorted(names, key=lambda n: ORDER.index(n) if n in ORDER else len(ORDER))   # sqil first, ptq last
    pairs = []
    for i, a in enumerate(order):
        for b in order[i + 1:]:
            for where in ("salient", "other"):
                seed, va, vb = [], [], []
                for d in data:
                    if a not in d.errors or b not in d.errors:
                        continue
                    mask = d.salient if where == "salient" else ~d.salient
                    for ep in np.unique(d.episode[mask]):
                        m = mask & (d.episode == ep)
                        seed.append(d.seed)
                        va.append(d.errors[a][m].mean())
                        vb.append(d.errors[b][m].mean())
                if not va:
                    continue
                c = compare(seed, ["demos"] * len(seed), va, vb)
                pairs.append({"pair": f"{a} - {b}", "states": where, "seeds": c.seeds, "demo_episodes": c.n,
                              "difference": c.difference, "ci_low": c.ci_low, "ci_high": c.ci_high,
                              "resolved": bool(c.ci_low > 0 or c.ci_high < 0), "ci_method": c.method})
    return pd.DataFrame(rows), pd.DataFrame(pairs)


def _tenth(d: SeedData, n: int) -> np.ndarray:
    """Each state's ``n``-th of its episode: its step over the episode's last scored step + 1."""
    last = {ep: d.t[d.episode == ep].max() + 1 for ep in np.unique(d.episode)}
    return np.floor(d.t / np.array([last[ep] for ep in d.episode]) * n)


def phases(data: list[SeedData], n: int = 10, rescored: dict[int, np.ndarray] | None = None,
           rescored_name: str = "") -> "pd.DataFrame":  # noqa: F821
    """Per ``n``-th of an episode: the share of its states that are salient and each policy's mean error
    there, means over seeds; with ``rescored`` ({seed: salient mask}), that mask's share too."""
    import pandas as pd

    rows = []
    for k in range(n):
        share, again, errors = [], [], {}
        for d in data:
            m = _tenth(d, n) == k
            if not m.any():
                continue
            share.append(d.salient[m].mean())
            if rescored is not None:
                again.append(rescored[d.seed][m].mean())
            for name, err in d.errors.items():
                errors.setdefault(name, []).append(err[m].mean())
        rows.append({"phase": f"{k / n:.1f}-{(k + 1) / n:.1f}", "salient_share": float(np.mean(share)),
                     **({f"salient_share_{rescored_name}": float(np.mean(again))} if rescored is not None else {}),
                     **{f"error_{name}": float(np.mean(v)) for name, v in errors.items()}})
    return pd.DataFrame(rows)


def sis_check(cfg, by_seed: dict, data: list[SeedData], p: float, samples: int):
    """SIS scored again on each seed's states, from another draw and from ``samples`` draws averaged, against
    the SIS the split used: Spearman's rho and the top-p overlap (chance: p), means over seeds; and each
    seed's top-p mask under the ``samples``-draw SIS."""
    import pandas as pd
    from scipy.stats import spearmanr

    from sqil_exp.saliency import top_p_mask

    base = int(cfg.saliency.samples)
    rows, masks = [], {}
    for name, draws, offset in ((f"another draw ({base} sample{'s' * (base > 1)})", base, 1),
                                (f"{samples} samples averaged", samples, 2)):
        rho, overlap = [], []
        for d in data:
            again = score_sis(cfg, by_seed[d.seed], d.obs, int(cfg.saliency.seed) + offset, draws)
            mask, _ = top_p_mask(again, p)
            rho.append(spearmanr(d.sis, again).statistic)
            overlap.append((mask & d.salient).sum() / max(d.salient.sum(), 1))
            if draws == samples:
                masks[d.seed] = mask
        rows.append({"rescoring": name, "samples": draws, "seeds": len(data), "rho_with_sis": float(np.mean(rho)),
                     "top_p_overlap": float(np.mean(overlap)), "chance": p})
    return pd.DataFrame(rows), masks


def plot(d: SeedData, episode: int, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    eps = np.unique(d.episode)
    ep = eps[min(episode, len(eps) - 1)]
    m = d.episode == ep
    t, sal = d.t[m], d.salient[m]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 5), sharex=True, gridspec_kw={"height_ratios": [1, 2]})
    top.plot(t, d.sis[m], color="black", lw=1)
    top.set_ylabel("SIS (FP)")
    for ax in (top, bottom):
        for x in t[sal]:
            ax.axvspan(x - 0.5, x + 0.5, color="tab:orange", alpha=0.15, lw=0)
    for name, err in d.errors.items():
        bottom.plot(t, err[m], lw=1, label=name)
    bottom.set_yscale("log")
    bottom.set_ylabel("||a - a_FP||")
    bottom.set_xlabel(f"step (episode {ep}, training seed {d.seed}; shaded: top-p salient)")
    bottom.legend(fontsize=8)
    top.set_title("\n".join(textwrap.wrap(title, 110)), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--p", type=float, default=None, help="the salient share (default: the SQIL run's method.p)")
    ap.add_argument("--out", type=Path, default=None, help="reports/NAME: writes NAME.{csv,md,png}, NAME_pairs.csv")
    ap.add_argument("--plot-episode", type=int, default=0)
    ap.add_argument("--closed-loop", type=int, default=0, metavar="N",
                    help="on the states FP visits in its first N evaluation episodes of each condition, not the demos'")
    ap.add_argument("--sis-check", type=int, default=0, metavar="S",
                    help="score SIS again (another draw; S draws averaged) and compare its top-p set with the one used")
    args = ap.parse_args(argv)

    import pandas as pd
    import torch

    torch.set_num_threads(1)
    by_seed, sis, cfg, run_p = load_runs(args.runs)
    p = args.p if args.p is not None else (run_p if run_p is not None else 0.2)
    if args.closed_loop:
        data = [seed_errors(s, by_seed[s], closed_loop_states(cfg, by_seed[s], args.closed_loop), p)
                for s in sorted(by_seed)]
        where = (f"states the FP policy visits (every {cfg.saliency.every_k}th of the first {args.closed_loop} "
                 f"evaluation episodes of each condition, SIS scored on them)")
    else:
        data = [seed_errors(s, by_seed[s], demo_states(s, by_seed[s], sis[s]), p) for s in sorted(by_seed)]
        where = "SIS-scored demo states"
    table, pairs = summary(data)
    check, masks = sis_check(cfg, by_seed, data, p, args.sis_check) if args.sis_check else (None, None)
    by_phase = phases(data, rescored=masks, rescored_name=f"{args.sis_check}_samples")
    unit = "rollout" if args.closed_loop else "demo"
    pairs = pairs.rename(columns={"demo_episodes": f"{unit}_episodes"})
    head = (f"{cfg.env.name}: action error to FP on the {sum(len(d.sis) for d in data)} {where} of "
            f"{len(data)} training seed(s); salient = the top {p:g} by SIS")
    with pd.option_context("display.width", 160, "display.max_columns", 20):
        print(head)
        print(table.to_string(index=False, float_format=lambda x: f"{x:.4g}"))
        print(pairs.drop(columns="ci_method").to_string(index=False, float_format=lambda x: f"{x:.4g}"))
        print(by_phase.to_string(index=False, float_format=lambda x: f"{x:.4g}"))
        if check is not None:
            print(check.to_string(index=False, float_format=lambda x: f"{x:.4g}"))
    if args.out is not None:
        from sqil_exp.provenance import commit

        args.out.parent.mkdir(parents=True, exist_ok=True)
        table.to_csv(args.out.with_suffix(".csv"), index=False)
        pairs.to_csv(args.out.parent / f"{args.out.name}_pairs.csv", index=False)
        by_phase.to_csv(args.out.parent / f"{args.out.name}_phases.csv", index=False)
        if check is not None:
            check.to_csv(args.out.parent / f"{args.out.name}_sis_check.csv", index=False)
        plot(data[0], args.plot_episode, args.out.with_suffix(".png"), head)
        runs = " ".join(str(r) for r in args.runs)
        made = sorted({json.loads((r / "metrics.json").read_text()).get("commit", "?") for r in args.runs
                       if (r / "metrics.json").exists()})
        scale = (f"Scale: demo episodes {cfg.demos.episodes}, FP steps {cfg.trainer.fp.steps}, fine-tune steps "
                 f"{cfg.trainer.finetune.steps}, training seeds {', '.join(map(str, sorted(by_seed)))}; the runs' code: "
                 f"commit {', '.join(made)}.")
        md = [f"# {cfg.env.name}: where the action errors fall", "",
              f"Generated by `python scripts/salient_error.py {runs} --out {args.out}"
              f"{'' if args.p is None else f' --p {args.p:g}'}{f' --closed-loop {args.closed_loop}' if args.closed_loop else ''}"
              f"{f' --sis-check {args.sis_check}' if args.sis_check else ''}`"
              f" at commit {commit()}.", "", scale, "", head + ".",
              "Closed-loop states: the FP policy's own, which no fine-tune trained on." if args.closed_loop else
              "The demo states are those the fine-tunes trained on: the errors are in-sample.", "",
              table.to_markdown(index=False, floatfmt=".4g"), "",
              "sis_error_rho: Spearman's rank correlation of SIS with the policy's error over the states, within "
              "each seed (mean over seeds).", "",
              f"By tenth of an episode: the share of its states that are salient (the top {p:g} overall) and each "
              "policy's mean error there (means over seeds):", "",
              by_phase.to_markdown(index=False, floatfmt=".4g"), "",
              *([f"SIS scored again on the same states (`--sis-check {args.sis_check}`), against the SIS the split used: "
                 f"Spearman's rho, and the share of its top-{p:g} states that are also the rescoring's (chance: {p:g}); "
                 f"the phases table's salient_share_{args.sis_check}_samples is the {args.sis_check}-sample SIS's split:", "",
                 check.to_markdown(index=False, floatfmt=".4g"), ""] if check is not None else []),
              f"Paired differences (units: {unit} episodes; 95 % CI as the tables', training seeds then episodes):", "",
              pairs.to_markdown(index=False, floatfmt=".4g"), "", f"![{args.out.name}]({args.out.name}.png)", ""]
        args.out.with_suffix(".md").write_text("\n".join(md))


if __name__ == "__main__":
    main()

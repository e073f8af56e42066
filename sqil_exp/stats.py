"""Paired comparisons of two methods on the same evaluation episodes: the difference, its 95 % CI,
the exact sign test and the minimum detectable effect.

Every method of a table is evaluated on the same episode list (:func:`sqil_exp.evaluate.episode_jobs`:
the same env seeds, LIBERO initial states or routes), so two runs of one training seed can be compared
episode by episode. An episode's key is ``(task, condition, eval_seed, episode)``; a pair of runs is
two methods at the same training seed (and task). With ``x_A`` and ``x_B`` the metric of one episode
under methods A and B (a success as 0 or 1 times the table's scale, or a return), its paired
difference is ``d = x_A - x_B``.

The estimate. ``D = mean over training seeds s of D_s``, ``D_s`` the mean of ``d`` over seed s's paired
episodes (each run's own mean, then the mean over seeds: the table's cells minus one another).

Its 95 % confidence interval, a stratified, hierarchical percentile bootstrap (:func:`bootstrap_ci`):
- one training seed: the episodes are redrawn with replacement within each stratum (task x
  condition, e.g. each LIBERO task of a suite): ``scipy.stats.bootstrap`` (percentile) with one
  sample per stratum (it redraws each sample on its own) and the statistic ``sum_t n_t m*_t / N``,
  ``m*_t = m_t + sqrt(n_t/(n_t-1)) (mean of the redrawn stratum - m_t)`` (a redraw of n values has
  (n-1)/n of their variance; strata of 3-5 LIBERO episodes would make the interval short). A
  stratum of one episode falls back to the numpy resampler;
- several (k) training seeds: a seeded numpy resampler (``numpy.random.default_rng``), two stages
  per replicate. Stage 1 draws k of the k seed means ``D_s`` with replacement, after shrinking them
  about ``D`` to the between-seed variance component ``tau^2 = max(0, S_D^2 - mean_s v_s)``
  (``S_D^2`` their variance, ``v_s`` the variance of ``D_s`` from its own episodes, stratified; Davison
  & Hinkley 1997, sec. 3.8), scaled by ``sqrt(k/(k-1))`` and by ``t_{k-1,0.975} / z_0.975`` (tau^2
  rests on k - 1 degrees of freedom). Stage 2 redraws each drawn seed's episodes within each stratum
  (as above) and adds the move of its mean. The interval is the 2.5 and 97.5 percentiles of the
  replicates. With 2-3 seeds and a training-seed spread much larger than the episodes' the interval
  still covers a little less than 95 % (about 88-90 % in ``tests/test_stats.py``'s regimes); the
  report prints the seed count beside each pair.
For success rates the interval is cut to the range a difference of two rates can take, [-scale, +scale]
(the scale of a success: 1, or 100 for percent): the true difference lies there, so cutting keeps the
coverage, and a 2-seed interval that rests on t_1 reads as what it says, that the pair is not resolved,
instead of as [-520, +515] points. The method string then ends in "cut to the rates' range".
``SE`` is the standard deviation of the bootstrap replicates. The minimum detectable effect at
80 % power and a two-sided alpha of 0.05 is ``MDE = (z_0.975 + z_0.8) SE = (1.960 + 0.842) SE =
2.80 SE`` (:func:`mde`): a true difference of MDE is found (CI excluding 0) in 80 % of repetitions
of the table at its n. A pair is *resolved* when its CI excludes 0.

For success rates also the exact sign test (McNemar's exact test) on the discordant episodes, those
solved by one method only: ``scipy.stats.binomtest(min(a, b), a + b, 0.5)``, two-sided.
"""
from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats as st

Z_ALPHA = float(st.norm.ppf(0.975))      # 1.960: two-sided alpha 0.05
Z_POWER = float(st.norm.ppf(0.8))        # 0.842: 80 % power
N_RESAMPLES = 2000


class UnpairedEpisodes(UserWarning):
    """Episodes one run of a pair has and the other has not (dropped from the pair)."""


def mde(se: float, alpha: float = 0.05, power: float = 0.8) -> float:
    """The minimum detectable effect ``(z_{1-alpha/2} + z_power) * se`` (2.80 se at the defaults)."""
    return float((st.norm.ppf(1 - alpha / 2) + st.norm.ppf(power)) * se)


def sign_test(a: int, b: int) -> float:
    """Two-sided exact sign test (McNemar's exact test) on ``a`` against ``b`` discordant pairs:
    ``scipy.stats.binomtest(a, a + b, 0.5)``; 1 when there are none."""
    n = a + b
    return 1.0 if n == 0 else float(st.binomtest(a, n, 0.5).pvalue)


# ---------------------------------------------------------------- episodes and pairing
def episodes_file(run_dir: str | Path, stage_name: str = "evaluate") -> Path | None:
    """A run's evaluation log (``stage_name``: its own ``evaluate``, or a reference's, ``evaluate_fp``): the
    stage named in ``stages.json``, else the run folder's ``stages/<stage_name>/episodes.jsonl`` link; None
    when there is none."""
    run_dir = Path(run_dir)
    f = run_dir / "stages.json"
    stage = json.loads(f.read_text()).get(stage_name) if f.exists() else None
    for log in ([Path(stage["path"]) / "episodes.jsonl"] if stage else []) + [run_dir / f"stages/{stage_name}/episodes.jsonl"]:
        if log.exists():
            return log
    return None


def episode_values(rows: list[dict], field: str, scale: float = 1.0) -> dict[tuple, float]:
    """``(condition, eval_seed, episode) -> field * scale`` of each logged episode; ``field`` is ``success``,
    ``return`` or a domain metric (e.g. ``driving_score``). A failed episode (``ok`` false) counts 0, as in
    :func:`sqil_exp.evaluate.summarize`; a re-logged episode keeps its last line."""
    return {(r.get("condition"), r["eval_seed"], r["episode"]): scale * float(r.get(field, 0.0) or 0.0) for r in rows}


def read_episodes(run_dir: str | Path, stage_name: str = "evaluate") -> list[dict] | None:
    """The episodes of a run's evaluation log (None: no log); ``stage_name`` as in :func:`episodes_file`."""
    log = episodes_file(run_dir, stage_name)
    if log is None:
        return None
    rows = []
    for line in log.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:       # a torn last line of a killed evaluation
            continue
    return rows


def pair_episodes(a: dict[tuple, float], b: dict[tuple, float], what: str = "") -> list[tuple[tuple, float, float]]:
    """``(key, x_A, x_B)`` of the episodes both runs have, in key order; an episode only one has is dropped
    with an :class:`UnpairedEpisodes` warning naming how many (``what`` says which pair)."""
    common = sorted(a.keys() & b.keys(), key=lambda k: tuple(map(str, k)))
    only_a, only_b = len(a) - len(common), len(b) - len(common)
    if only_a or only_b:
        warnings.warn(f"{what}: {only_a + only_b} unmatched episodes dropped ({only_a} of the first run's, "
                      f"{only_b} of the second's)", UnpairedEpisodes, stacklevel=2)
    return [(k, a[k], b[k]) for k in common]


# ---------------------------------------------------------------- the difference and its interval
@dataclass
class Comparison:
    """One pair's paired difference (method A - method B)."""
    n: int                    # paired episodes
    seeds: int                # training seeds
    difference: float
    ci_low: float
    ci_high: float
    se: float
    mde: float
    method: str               # how the interval was computed
    both: int | None = None   # success rates: the four outcomes and the sign test
    first_only: int | None = None
    second_only: int | None = None
    neither: int | None = None
    sign_p: float | None = None

    @property
    def resolved(self) -> bool:
        """The CI excludes 0."""
        return self.ci_low > 0 or self.ci_high < 0


def _groups(seed: np.ndarray, stratum: np.ndarray, d: np.ndarray) -> list[list[np.ndarray]]:
    """d split by training seed, then by stratum."""
    out = []
    for s in np.unique(seed):
        m = seed == s
        out.append([d[m][stratum[m] == t] for t in np.unique(stratum[m])])
    return out


def _estimate(groups: list[list[np.ndarray]]) -> float:
    return float(np.mean([np.concatenate(g).mean() for g in groups]))


def _inflation(n: int) -> float:
    """sqrt(n / (n - 1)): a redraw of n values with replacement has (n-1)/n of their variance."""
    return float(np.sqrt(n / (n - 1))) if n > 1 else 0.0


def _within(groups: list[list[np.ndarray]]) -> np.ndarray:
    """Each seed mean's variance from its episodes, stratified: sum_t (n_t/n)^2 s_t^2 / n_t."""
    out = []
    for g in groups:
        n = sum(len(x) for x in g)
        out.append(sum((len(x) / n) ** 2 * x.var(ddof=1) / len(x) for x in g if len(x) > 1))
    return np.array(out)


def _numpy_bootstrap(groups: list[list[np.ndarray]], n_resamples: int, rng: np.random.Generator,
                     confidence: float = 0.95) -> np.ndarray:
    """Replicates of the two-stage bootstrap (seeds, then episodes within each stratum); see the module."""
    k = len(groups)
    sizes = np.array([sum(len(x) for x in g) for g in groups])
    means = np.array([np.concatenate(g).mean() for g in groups])
    # dev[j, s, b]: how far seed s's mean moves when its episodes are redrawn within each stratum (each
    # stratum's move scaled by sqrt(n_t/(n_t-1))), for slot j of replicate b: independent redraws for each
    # slot, so a seed drawn twice into one replicate is redrawn twice
    dev = np.zeros((k, k, n_resamples))
    for s, g in enumerate(groups):
        for x in g:
            idx = rng.integers(0, len(x), size=(k, n_resamples, len(x)))
            dev[:, s, :] += len(x) * _inflation(len(x)) * (x[idx].mean(axis=2) - x.mean())
        dev[:, s, :] /= sizes[s]
    if k == 1:
        return means[0] + dev[0, 0]
    centre = means.mean()
    # the seed level: the seed means shrunk about the estimate to the between-seed variance component
    # tau^2 = max(0, S_m^2 - mean within variance), redrawn k of k, scaled by sqrt(k/(k-1)) and by
    # t_{k-1} / z (the component is estimated from k - 1 degrees of freedom)
    s2 = means.var(ddof=1)
    tau2 = max(0.0, s2 - _within(groups).mean())
    shrink = np.sqrt(tau2 / s2) if s2 > 0 else 0.0
    q = 0.5 + confidence / 2
    widen = _inflation(k) * st.t.ppf(q, k - 1) / st.norm.ppf(q)
    pick = rng.integers(0, k, size=(n_resamples, k))
    seed_part = centre + widen * shrink * (means[pick].mean(axis=1) - centre)
    episode_part = dev[np.arange(k)[None, :], pick, np.arange(n_resamples)[:, None]].mean(axis=1)
    return seed_part + episode_part


def bootstrap_ci(seed, stratum, d, n_resamples: int = N_RESAMPLES, rng_seed: int = 0,
                 confidence: float = 0.95) -> tuple[float, float, float, float, str]:
    """``(estimate, low, high, se, method)`` of the mean paired difference ``d``, episodes labelled by training
    ``seed`` and ``stratum`` (task x condition); see the module for the two resamplers."""
    seed, d = np.asarray(seed), np.asarray(d, dtype=float)
    stratum = np.asarray([str(x) for x in stratum])
    groups = _groups(seed, stratum, d)
    est = _estimate(groups)
    if np.ptp(d) == 0:                                    # every episode the same difference
        return est, est, est, 0.0, "no spread"
    alpha = (1 - confidence) / 2
    if len(groups) == 1 and all(len(x) >= 2 for x in groups[0]):
        sizes = np.array([len(x) for x in groups[0]], dtype=float)
        centres = [x.mean() for x in groups[0]]
        factors = [_inflation(len(x)) for x in groups[0]]

        def statistic(*samples, axis=-1):     # each stratum's redrawn mean, its move scaled by sqrt(n/(n-1))
            return sum(n * (m + f * (np.mean(x, axis=axis) - m))
                       for n, m, f, x in zip(sizes, centres, factors, samples)) / sizes.sum()

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = st.bootstrap(tuple(groups[0]), statistic, n_resamples=n_resamples, confidence_level=confidence,
                               method="percentile", random_state=np.random.default_rng(rng_seed))
        lo, hi = res.confidence_interval
        if np.isfinite(lo) and np.isfinite(hi):
            return est, float(lo), float(hi), float(res.standard_error), "scipy.stats.bootstrap, episodes by stratum"
    reps = _numpy_bootstrap(groups, n_resamples, np.random.default_rng(rng_seed), confidence)
    lo, hi = np.quantile(reps, [alpha, 1 - alpha])
    how = "numpy, episodes by stratum" if len(groups) == 1 else "numpy, seeds then episodes by stratum"
    return est, float(lo), float(hi), float(reps.std(ddof=1)), how


def compare(seed, stratum, a, b, rate: bool = False, n_resamples: int = N_RESAMPLES,
            rng_seed: int = 0) -> Comparison:
    """The paired comparison of the per-episode values ``a`` (method A) and ``b`` (method B); ``rate``: the
    values are successes (0 or the scale), and the four outcomes and the sign test come too."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    est, lo, hi, se, how = bootstrap_ci(seed, stratum, a - b, n_resamples, rng_seed)
    bound = max(a.max(initial=0.0), b.max(initial=0.0))     # a success's scale (a rate's values are 0 or it)
    if rate and bound > 0 and (lo < -bound or hi > bound):
        lo, hi, how = max(lo, -bound), min(hi, bound), how + ", cut to the rates' range"
    c = Comparison(n=len(a), seeds=len(set(np.asarray(seed).tolist())), difference=est, ci_low=lo, ci_high=hi,
                   se=se, mde=mde(se), method=how)
    if rate:
        wa, wb = a > 0, b > 0
        c.both, c.first_only = int((wa & wb).sum()), int((wa & ~wb).sum())
        c.second_only, c.neither = int((~wa & wb).sum()), int((~wa & ~wb).sum())
        c.sign_p = sign_test(c.first_only, c.second_only)
    return c

"""``scripts/salient_error.py``: each policy's action error to FP at the states SIS marks salient and at the
others, on the tiny cartpole chain's SQIL and QAT runs of one training seed."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from omegaconf import OmegaConf

from sqil_exp import pipeline
from sqil_exp.checkpoint import load_policy
from sqil_exp.demos import load_demos

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("salient_error", ROOT / "scripts" / "salient_error.py")
salient_error = sys.modules["salient_error"] = importlib.util.module_from_spec(spec)
spec.loader.exec_module(salient_error)


def _run(tiny, tmp_path: Path, method: str) -> Path:
    cfg = tiny(f"method={method}", "seed=1")
    run = tmp_path / method
    pipeline.run(cfg, run)
    (run / ".hydra").mkdir()
    OmegaConf.save(OmegaConf.structured(cfg), run / ".hydra" / "config.yaml")   # what a Hydra run leaves
    return run


def test_errors_split_at_the_top_p_salient_states_and_pair_by_demo_episode(tiny, tmp_path):
    sqil, qat = _run(tiny, tmp_path, "sqil"), _run(tiny, tmp_path, "qat")
    out = tmp_path / "reports" / "cartpole_salient"
    salient_error.main([str(sqil), str(qat), "--p", "0.25", "--out", str(out)])

    table = pd.read_csv(out.with_suffix(".csv")).set_index("policy")
    assert list(table.index) == ["ptq", "sqil", "qat"]
    scored = np.load(sqil / "stages" / "saliency" / "sis.npz")["scored"]
    assert (table.salient_states + table.other_states == scored.sum()).all()
    assert (table.salient_states == round(0.25 * scored.sum())).all()

    # the PTQ row, computed here on its own: ||a_PTQ - a_FP|| over the scored demo states
    demos = load_demos(sqil / "stages" / "demos" / "demos.hdf5")
    x = torch.as_tensor(demos.obs[scored])
    with torch.no_grad():
        err = (load_policy(sqil / "stages" / "quantize" / "policy.pt").act(x)
               - load_policy(sqil / "stages" / "fp" / "policy.pt").act(x)).norm(dim=-1).numpy()
    assert table.loc["ptq", "error_salient"] * table.loc["ptq", "salient_states"] + \
        table.loc["ptq", "error_other"] * table.loc["ptq", "other_states"] == pytest.approx(err.sum(), rel=1e-5)

    assert table.sis_error_rho.between(-1, 1).all()

    # by tenth of an episode: the salient shares average back to p, and each phase's PTQ error is its own
    by_phase = pd.read_csv(out.parent / "cartpole_salient_phases.csv")
    assert len(by_phase) == 10
    t = demos.t[scored]
    tenth = np.floor(t / np.array([t[demos.episode[scored] == e].max() + 1 for e in demos.episode[scored]]) * 10)
    assert by_phase.error_ptq[3] == pytest.approx(err[tenth == 3].mean(), rel=1e-5)
    sizes = np.array([(tenth == k).sum() for k in range(10)])
    assert (by_phase.salient_share * sizes).sum() == pytest.approx(0.25 * scored.sum(), abs=1)

    pairs = pd.read_csv(out.parent / "cartpole_salient_pairs.csv")
    assert set(pairs.pair) == {"sqil - qat", "sqil - ptq", "qat - ptq"} and set(pairs.states) == {"salient", "other"}
    assert (pairs.ci_low <= pairs.difference).all() and (pairs.difference <= pairs.ci_high).all()
    assert (pairs.demo_episodes == 2).all()          # the tiny chain's two demos
    assert "scripts/salient_error.py" in out.with_suffix(".md").read_text() and out.with_suffix(".png").exists()


def test_closed_loop_states_are_the_fp_policys_own_every_kth(tiny, tmp_path):
    sqil, qat = _run(tiny, tmp_path, "sqil"), _run(tiny, tmp_path, "qat")
    out = tmp_path / "closed"
    salient_error.main([str(sqil), str(qat), "--closed-loop", "2", "--out", str(out)])
    table = pd.read_csv(out.with_suffix(".csv")).set_index("policy")
    cfg = OmegaConf.load(sqil / ".hydra" / "config.yaml")
    per_episode = -(-cfg.env.episode_length // cfg.saliency.every_k)       # cartpole never ends early
    assert (table.salient_states + table.other_states == 2 * per_episode).all()
    assert (table.error_salient > 0).all() and (table.error_other > 0).all()
    assert (pd.read_csv(tmp_path / "closed_pairs.csv").rollout_episodes == 2).all()


def test_runs_without_a_saliency_stage_are_refused_with_the_fix(tiny, tmp_path):
    qat = _run(tiny, tmp_path, "qat")
    with pytest.raises(SystemExit, match=r"seed\(s\) \[1\].*saliency stage; add the SQIL"):
        salient_error.main([str(qat)])


def test_sis_rescored_from_the_stages_seed_is_the_stages_sis(tiny, tmp_path):
    """score_sis is the saliency stage's computation: from the stage's seed it gives the stage's SIS."""
    sqil = _run(tiny, tmp_path, "sqil")
    cfg = OmegaConf.load(sqil / ".hydra" / "config.yaml")
    by_seed, sis, _, _ = salient_error.load_runs([sqil])
    obs, _, _, stage_sis = salient_error.demo_states(1, by_seed[1], sis[1])
    again = salient_error.score_sis(cfg, by_seed[1], obs, cfg.saliency.seed, cfg.saliency.samples)
    np.testing.assert_allclose(again, stage_sis, rtol=1e-6)
    other = salient_error.score_sis(cfg, by_seed[1], obs, cfg.saliency.seed + 1, cfg.saliency.samples)
    assert not np.allclose(other, stage_sis)              # another draw is another score


def test_sis_check_compares_the_top_p_set_with_rescorings(tiny, tmp_path):
    sqil, qat = _run(tiny, tmp_path, "sqil"), _run(tiny, tmp_path, "qat")
    out = tmp_path / "checked"
    salient_error.main([str(sqil), str(qat), "--p", "0.25", "--sis-check", "4", "--out", str(out)])
    check = pd.read_csv(tmp_path / "checked_sis_check.csv")
    assert list(check.samples) == [1, 4] and (check.chance == 0.25).all()
    assert check.rho_with_sis.between(-1, 1).all() and check.top_p_overlap.between(0, 1).all()
    by_phase = pd.read_csv(tmp_path / "checked_phases.csv")
    assert "salient_share_4_samples" in by_phase and by_phase.salient_share_4_samples.between(0, 1).all()
    assert "--sis-check 4" in out.with_suffix(".md").read_text()

"""Every config option composes into the typed schema; bad values fail early, naming the key."""
from __future__ import annotations

from pathlib import Path

import pytest
from hydra.errors import ConfigCompositionException
from omegaconf.errors import ConfigKeyError

from sqil_exp.config import ConfigError, to_typed

from .conftest import CONF, compose_cfg

GROUPS = ["env", "expert", "demos", "policy", "quantizer", "method", "saliency", "trainer", "eval"]


def _options(group: str) -> list[str]:
    root = CONF / group
    return sorted(str(p.relative_to(root).with_suffix("")) for p in root.rglob("*.yaml"))


OPTIONS = [(g, o) for g in GROUPS for o in _options(g)]
EXPERIMENTS = _options("experiment")
# a domain's env options compose beside that domain's expert (the default expert is DMC's SAC)
DOMAIN_CONTEXT = {"highway/": ["expert=idm", "policy=cilrs", "saliency=blur"], "libero/": ["expert=scripted"]}


@pytest.mark.parametrize("group,option", OPTIONS, ids=[f"{g}={o}" for g, o in OPTIONS])
def test_every_group_option_composes_and_types(group, option):
    context = [o for prefix, extra in DOMAIN_CONTEXT.items() if option.startswith(prefix) for o in extra]
    cfg = to_typed(compose_cfg([f"{group}={option}", *context]))
    assert getattr(cfg, group) is not None


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_experiment_composes(experiment):
    to_typed(compose_cfg([f"+experiment={experiment}"]))


@pytest.mark.parametrize("experiment,episodes", [("dmc_w4a4", 50), ("highway_w4a4", 50), ("libero_awq", 50)])
def test_eval_paper_is_each_domains_paper_protocol(experiment, episodes):
    """eval=paper: 3 rounds; on LIBERO one episode from each of a task's 50 fixed initial states; DMC keeps
    its table's 50 episodes a round, driving its 50 per condition (more than the paper's 10: the tables buy power)."""
    cfg = to_typed(compose_cfg([f"+experiment={experiment}", "eval=paper"]))
    assert (cfg.eval.episodes, cfg.eval.seeds) == (episodes, 3)


def test_libero_cannot_evaluate_more_episodes_than_fixed_initial_states():
    with pytest.raises(ConfigError, match="eval.episodes: got 51; a LIBERO task has 50 fixed initial states"):
        to_typed(compose_cfg(["+experiment=libero_awq", "eval.episodes=51"]))


def test_the_method_names_a_config_accepts_are_the_files_of_conf_method():
    from sqil_exp.config import METHODS

    assert sorted(METHODS) == sorted(p.stem for p in (CONF / "method").glob("*.yaml"))


@pytest.mark.parametrize("name", ["fp", "ptq", "qat", "qrd", "sqil", "lppd", "sqil_visits"])
def test_every_method_builds_its_objective(name, tiny):
    """The objective each method names is the paper's: which terms are on, and how states are weighed."""
    m = tiny(f"method={name}").method
    expected = {"fp": (1, 0, False), "ptq": (1, 0, False), "qat": (1, 0, True), "qrd": (0, 1, True),
                "sqil": (1, 1, True), "lppd": (0, 1, True), "sqil_visits": (1, 1, True)}[name]
    assert (m.bc_weight, m.distill_weight, m.finetune) == expected
    if m.distill_weight:
        assert m.weighting == ("uniform" if name == "lppd" else "sis")


@pytest.mark.parametrize("override,key", [
    ("method.beta=0.5", "method.beta"),
    ("method.p=1.5", "method.p"),
    ("method.p=0", "method.p"),
    ("quantizer.weight_bits=1", "quantizer.weight_bits"),
    ("quantizer.act_bits=1", "quantizer.act_bits"),
    ("demos.episodes=0", "demos.episodes"),
    ("saliency.every_k=0", "saliency.every_k"),
    ("saliency.grid=0", "saliency.grid"),
    ("method.distance=cosine", "method.distance"),
    ("stop_after=evaluation", "stop_after"),
    ("trainer.fp.lr_schedule=linear", "trainer.fp.lr_schedule"),
    ("trainer.finetune.warmup_steps=-1", "trainer.finetune.warmup_steps"),
    ("trainer.fp.ema_decay=1.0", "trainer.fp.ema_decay"),
    ("saliency.score=logits", "saliency.score"),
    ("saliency.score=mean_action", "saliency.score"),       # the default MLP policy has no action tokens
    ("method.distance=logits_mse", "method.distance"),      # ... nor logits over action bins
    ("quantizer.first_bits=1", "quantizer.first_bits"),
])
def test_out_of_range_values_fail_naming_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        to_typed(compose_cfg([override]))


def test_the_authors_logits_distance_is_a_token_policys_option():
    cfg = to_typed(compose_cfg(["policy=vla", "method=sqil", "method.distance=logits_mse"]))
    assert cfg.method.distance == "logits_mse"


@pytest.mark.parametrize("override", ["method.betta=2", "quantizer.bits=4", "env.episode_lenght=10"])
def test_misspelt_keys_fail_at_compose_time(override):
    with pytest.raises((ConfigCompositionException, ConfigKeyError), match=override.split("=")[0].split(".")[-1]):
        compose_cfg([override])


def test_wrong_type_fails_naming_the_key():
    with pytest.raises((ConfigCompositionException, ConfigError), match="beta"):
        to_typed(compose_cfg(["method.beta=high"]))


def test_hyperparameters_live_only_in_conf():
    """beta, p, k, N defaults are written in conf/ and nowhere in the package's code paths."""
    src = Path(__file__).resolve().parents[1] / "sqil_exp"
    for f in src.rglob("*.py"):
        if f.name == "config.py":
            continue
        text = f.read_text()
        for pattern in ("beta=2", "p=0.2", "every_k=4", "grid=8"):
            assert pattern not in text, f"{f} hard-codes {pattern}"


def test_the_libero_validation_split_starts_at_initial_state_40_and_is_its_own_stage():
    from sqil_exp import evaluate, pipeline

    report = to_typed(compose_cfg(["+experiment=libero_awq", "method=fp"]))
    val = to_typed(compose_cfg(["+experiment=libero_awq", "method=fp", "eval=libero_validation"]))
    jobs = evaluate.episode_jobs(val.eval, ["0"])
    assert [j["episode"] for j in jobs] == list(range(40, 50))
    assert {j["episode"] for j in evaluate.episode_jobs(report.eval, ["0"])}.isdisjoint(range(40, 50))
    a, b = pipeline.plan(report), pipeline.plan(val)
    assert a["fp"] == b["fp"] and a["evaluate"] != b["evaluate"]     # the same policy, other episodes
    with pytest.raises(ConfigError, match="eval.first_episode: got 45: with eval.episodes=10 episodes would start "
                                          "from initial states up to 54"):
        to_typed(compose_cfg(["+experiment=libero_awq", "eval=libero_validation", "eval.first_episode=45"]))


def test_the_first_layers_own_bits_need_that_layer_quantized():
    with pytest.raises(ConfigError, match=r"quantizer\.first_bits: got 8; .*quantize_first=true"):
        to_typed(compose_cfg(["quantizer.first_bits=8", "quantizer.quantize_first=false"]))

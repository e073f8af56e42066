"""Every registered domain provides the adapter contract, and the generic modules never name a domain."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from sqil_exp.config import ConfigError, to_typed
from sqil_exp.domains import DOMAINS, EXPERTS, Domain, Expert, ImageSpec, ObsSpec, file_instruction, reset_options
from sqil_exp.policies import make_policy

from .conftest import compose_cfg
from .test_config import DOMAIN_CONTEXT

CONTRACT = ("make_env", "conditions", "reset_options", "train_expert", "load_expert", "record_demos", "obs_spec",
            "instruction", "check")
GENERIC = ("training.py", "saliency.py", "pipeline.py", "evaluate.py", "demos.py")
PACKAGE = Path(__file__).resolve().parents[1] / "sqil_exp"


def _env_option(domain: str) -> list[str]:
    """A config of ``domain``: the first option of ``conf/env/<domain>/`` with its context."""
    options = sorted((PACKAGE.parent / "conf" / "env" / domain).glob("*.yaml"))
    if not options:
        return []
    return [f"env={domain}/{options[0].stem}", *DOMAIN_CONTEXT.get(f"{domain}/", [])]


@pytest.mark.parametrize("name", list(DOMAINS))
def test_every_domain_provides_the_adapter_contract(name):
    domain = DOMAINS[name]
    assert isinstance(domain, Domain) and domain.name == name
    for hook in CONTRACT:
        assert callable(getattr(domain, hook)), hook
    assert type(domain).make_env is not Domain.make_env, "make_env has no default"
    assert set(domain.eval_options) <= {"brightness", "paraphrase"}
    overrides = _env_option(name)
    assert overrides, f"no env option in conf/env/{name}/"
    cfg = to_typed(compose_cfg(overrides))
    assert cfg.env.domain == name
    conds = domain.conditions(cfg.env)
    assert isinstance(conds, list) and conds
    options = domain.reset_options(cfg.env, {"condition": conds[0], "episode": 0, "env_seed": 0})
    assert options is None or isinstance(options, dict)
    spec = domain.obs_spec(cfg.env, [])
    assert isinstance(spec, ObsSpec) and all(isinstance(i, ImageSpec) for i in spec.images)
    assert domain.instruction({}) is None          # a file without the domain's attributes carries none
    domain.check(cfg)


@pytest.mark.parametrize("name", list(EXPERTS))
def test_every_expert_is_registered_under_its_kind(name):
    expert = EXPERTS[name]
    assert isinstance(expert, Expert) and expert.name == name
    assert type(expert).train is not Expert.train


def test_domains_own_their_obs_spec_reset_protocol_instruction_and_checks():
    import json

    keys = ["agentview_rgb", "eye_in_hand_rgb", "ee_pos", "instruction"]
    assert DOMAINS["libero"].obs_spec(None, keys).images[0] == ImageSpec("agentview_rgb", channels_last=True)
    assert DOMAINS["highway"].obs_spec(None, ["image", "speed", "command"]).images == (ImageSpec("image"),)
    assert DOMAINS["dmc"].obs_spec(None, []).images == ()
    cfg = to_typed(compose_cfg(_env_option("libero") + ["env.init_states=3", "eval.episodes=3"]))
    assert [reset_options(cfg.env, {"episode": i})["init_state"] for i in range(5)] == [0, 1, 2, 0, 1]
    assert file_instruction({"problem_info": json.dumps({"language_instruction": "open the drawer"})}) == "open the drawer"
    with pytest.raises(ConfigError, match="eval.episodes: got 4; a LIBERO task has 3 fixed initial states"):
        to_typed(compose_cfg(_env_option("libero") + ["env.init_states=3", "eval.episodes=4"]))


@pytest.mark.parametrize("kind", ["mlp", "cilrs", "vla"])
def test_every_policy_fits_its_data_stats(kind):
    assert callable(getattr(type(make_policy_of(kind)), "fit_data_stats", None))


def make_policy_of(kind: str):
    cfg = to_typed(compose_cfg([f"policy={kind}"] + ({"vla": _env_option("libero"),
                                                       "cilrs": _env_option("highway")}.get(kind, []))))
    if kind == "mlp":
        return make_policy(cfg.policy, 5, 2)
    if kind == "cilrs":
        return make_policy(cfg.policy, {"image": (4, 128, 64)}, 2)
    shapes = {**{k: (128, 128, 3) for k in cfg.policy.cameras}, **{k: (3,) for k in cfg.policy.proprio}}
    return make_policy(cfg.policy, shapes, 7)


_NAMES = "|".join(DOMAINS)
BRANCHES = [re.compile(r"domain\s*==|domain\s*!="), re.compile(rf"[\"']({_NAMES})[\"']"),
            re.compile(r"isinstance\([^)]*(Libero|Highway|Dmc)")]


@pytest.mark.parametrize("module", GENERIC)
def test_generic_modules_never_name_a_domain(module):
    text = (PACKAGE / module).read_text()
    found = [f"{module}:{i}: {line.strip()}" for i, line in enumerate(text.splitlines(), 1)
             if any(p.search(line) for p in BRANCHES)]
    assert not found, "\n".join(found)

"""The policy contract (``sqil_exp/policies/base.py``), checked on every registered policy kind with tiny
synthetic demos: what the pipeline asks of a policy, each hook once. A new policy package passes here
before any stage runs it."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from sqil_exp.config import to_typed
from sqil_exp.demos import Demos, encode_instruction
from sqil_exp.deploy import EXPORTERS
from sqil_exp.policies import make_policy
from sqil_exp.policies.base import POLICIES, Policy, known_kinds, policy_class
from sqil_exp.checkpoint import load_policy

from .conftest import compose_cfg

PACKAGE = Path(__file__).resolve().parents[1] / "sqil_exp"
N, A = 12, 3                # demo steps, action dimensions


def _demos(kind: str, policy_cfg) -> tuple[Demos, object]:
    """Tiny demos in the observation layout the kind reads, and the obs_shape make_policy takes."""
    rng = np.random.default_rng(0)
    if kind == "mlp":
        obs = rng.normal(size=(N, 5)).astype(np.float32)
        shape = 5
    elif kind == "cilrs":
        obs = {"image": rng.integers(0, 256, (N, 4, 32, 32), dtype=np.uint8),
               "speed": rng.uniform(0, 30, (N, 1)).astype(np.float32), "command": rng.integers(0, 3, (N, 1))}
        shape = {k: v.shape[1:] for k, v in obs.items()}
    else:
        words = ["put the bowl on the plate", "open the drawer"]
        obs = {cam: rng.integers(0, 256, (N, 32, 32, 3), dtype=np.uint8) for cam in policy_cfg.cameras}
        obs["instruction"] = np.stack([encode_instruction(words[i % 2]) for i in range(N)])
        obs.update({k: rng.normal(size=(N, 3)).astype(np.float32) for k in policy_cfg.proprio})
        shape = {k: v.shape[1:] for k, v in obs.items()}
    demos = Demos(obs=obs, actions=rng.uniform(-1, 1, (N, A)).astype(np.float32), episode=np.zeros(N, int),
                  t=np.arange(N), returns=np.zeros(N))
    return demos, shape


def _tiny(kind: str):
    extra = {"vla": ["policy.size=tiny"], "cilrs": ["policy.width=4", "policy.hidden=16"],
             "mlp": ["policy.hidden=[16]"],
             "flow": ["policy.size=tiny", "policy.horizon=4", "policy.expert_width=32", "policy.integration_steps=3"]
             }.get(kind, [])
    return to_typed(compose_cfg([f"policy={kind}", *extra])).policy


def _obs(demos: Demos, idx: np.ndarray):
    from sqil_exp.obs import take, to_tensor
    return to_tensor(take(demos.obs, idx))


def test_every_policy_package_is_registered():
    assert known_kinds() == ["cilrs", "flow", "mlp", "vla"]
    for kind in known_kinds():
        assert policy_class(kind) is POLICIES[kind] and POLICIES[kind].kind == kind


@pytest.mark.parametrize("kind", known_kinds())
def test_a_policy_meets_the_contract(kind):
    torch.manual_seed(0)
    cfg = _tiny(kind)
    demos, shape = _demos(kind, cfg)
    policy = make_policy(cfg, shape, A)
    assert isinstance(policy, Policy) and type(policy) is policy_class(kind)
    policy.fit_data_stats(demos, cfg)                       # normalisers, tokenizers: before training
    obs, action = _obs(demos, np.arange(4)), torch.as_tensor(policy.action_targets(demos)[:4])
    assert len(policy.action_targets(demos)) == len(demos)                # one BC target per demo step

    out = policy(obs, action) if policy.teacher_forced else policy(obs)
    nll = policy.head.nll(out, action)
    assert nll.shape == (4,) and torch.isfinite(nll).all()       # the BC loss, per state
    nll.mean().backward()                                        # and it trains
    assert any(p.grad is not None for p in policy.parameters())
    with torch.no_grad():
        target = policy.distill_target(obs, action, out)          # the teacher's side of D (itself here)
        for d in type(cfg).distances:                             # every D the config may name
            assert policy.head.distance(out, target, d).shape == (4,), d
            assert torch.allclose(policy.head.distance(out, target, d), torch.zeros(4), atol=1e-6), d
        aux = policy.aux_loss(out)
        assert aux is None or aux.shape == (4,)
        act = policy.eval().act(obs)
        assert act.shape == (4, A)
        for score in type(cfg).saliency_scores:                   # what SIS may measure moving
            assert policy.saliency_output(obs, score)(obs).shape[0] == 4, score
    assert policy.export_kind in EXPORTERS or policy.export_kind == "none"   # "none": no exporter yet
    if hasattr(policy, "quant_spec"):
        from sqil_exp.quant.spec import QuantSpec
        assert isinstance(policy.quant_spec(), QuantSpec)


@pytest.mark.parametrize("kind", known_kinds())
def test_a_config_asking_for_what_the_policy_lacks_is_refused(kind):
    cfg = type(_tiny(kind))
    for d in {"l2", "kl", "logits_mse"} - set(cfg.distances):
        with pytest.raises(Exception, match=f"method.distance: got '{d}'"):
            to_typed(compose_cfg([f"policy={kind}", f"method.distance={d}"]))


@pytest.mark.parametrize("kind", known_kinds())
def test_a_policy_pickled_when_its_kind_was_one_module_still_loads(kind, tmp_path):
    """Cached ``policy.pt`` files hold ``sqil_exp.policies.<kind>.<Class>``: the package resolves it."""
    cfg = _tiny(kind)
    demos, shape = _demos(kind, cfg)
    policy = make_policy(cfg, shape, A)
    cls = type(policy)
    module = cls.__module__
    cls.__module__ = f"sqil_exp.policies.{kind}"                  # the path before the package layout
    try:
        torch.save(policy, tmp_path / "policy.pt")
    finally:
        cls.__module__ = module
    loaded = load_policy(tmp_path / "policy.pt")                  # a legacy pickle loads as it always did
    assert type(loaded) is cls
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), policy.state_dict().values()))


GENERIC = ["training.py", "saliency.py", "pipeline.py", "evaluate.py", "config.py", "quant"]
NAMED = re.compile(r"(kind|policy_kind|name)\s*(==|!=|in)\s*[(\"'](mlp|cilrs|vla|CompactVLA)|"
                   r"isinstance\([^)]*(VLA|Cilrs|Mlp)|policies\.(mlp|cilrs|vla)\b")


@pytest.mark.parametrize("module", GENERIC)
def test_generic_modules_never_name_a_policy(module):
    files = sorted((PACKAGE / module).glob("*.py")) if (PACKAGE / module).is_dir() else [PACKAGE / module]
    found = [f"{f.name}:{i}: {line.strip()}" for f in files for i, line in enumerate(f.read_text().splitlines(), 1)
             if NAMED.search(line) and "import" not in line or re.search(r"from \.+policies\.(mlp|cilrs|vla)", line)]
    found = [x for x in found if "policies.cilrs.config" not in x and "policies.mlp.config" not in x
             and "policies.vla.config" not in x]
    assert not found, "\n".join(found)

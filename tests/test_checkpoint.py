"""Policy checkpoints (``sqil_exp/checkpoint.py``): state_dict + recipe, rebuilt bit for bit.

One case a state a stage writes: the FP policy of every registered kind; rtn_lsq PTQ and its LSQ fine-tune
(MLP, CILRS); AWQ and QuaRot (rtn and gptq rounding) on the tiny VLA, with and without QLoRA adapters.
Each: save -> load -> every state_dict entry equal, the same outputs, the same frozen parameters; the file
reads with ``torch.load(weights_only=True)``. A legacy pickle still loads; a file outlives a class move.
"""
from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from sqil_exp.config import AwqConfig, QuaRotConfig, RtnGroupConfig, RtnLsqConfig
from sqil_exp.errors import UserError
from sqil_exp.policies import make_policy
from sqil_exp.policies.base import known_kinds
from sqil_exp.checkpoint import (FORMAT, demo_recipe, extra_state, finetune_step, load_policy,
                                          quantize_step, save_policy)
from sqil_exp.quant.registry import Calibration, handler

from .test_policies import A, _demos, _obs, _tiny

W4A4 = RtnLsqConfig(weight_bits=4, act_bits=4)
W4_CHANNEL = RtnLsqConfig(weight_bits=4, act_bits=None, granularity="channel", quantize_first=False)
AWQ = AwqConfig(group_size=32, alpha_grid=4, lora_rank=4, lora_alpha=8.0)
AWQ_BOTH = AwqConfig(group_size=32, alpha_grid=4, parts="both", clip_search=True, lora_rank=4)
QUAROT = QuaRotConfig(group_size=32, rotation_seed=3, lora_rank=4)
QUAROT_GPTQ = QuaRotConfig(group_size=32, rounding="gptq", lora_rank=4)
RTN_GROUP = RtnGroupConfig(group_size=32, lora_rank=4)

# (policy kind, quantizer config or None, whether the fine-tune's preparation (and a training step) follows)
CASES = {f"fp-{k}": (k, None, False) for k in known_kinds()}
CASES.update({
    "rtn_lsq-mlp": ("mlp", W4A4, False), "rtn_lsq-mlp-lsq-finetuned": ("mlp", W4A4, True),
    "rtn_lsq-channel-weight-only-mlp": ("mlp", W4_CHANNEL, True),
    "rtn_lsq-cilrs": ("cilrs", W4A4, False), "rtn_lsq-cilrs-lsq-finetuned": ("cilrs", W4A4, True),
    "awq-vla": ("vla", AWQ, False), "awq-vla-lora": ("vla", AWQ, True), "awq-both-vla-lora": ("vla", AWQ_BOTH, True),
    "quarot-rtn-vla": ("vla", QUAROT, False), "quarot-rtn-vla-lora": ("vla", QUAROT, True),
    "quarot-gptq-vla": ("vla", QUAROT_GPTQ, False), "quarot-gptq-vla-lora": ("vla", QUAROT_GPTQ, True),
    "awq-flow": ("flow", AWQ, False), "awq-flow-lora": ("flow", AWQ, True),
    "rtn-group-vla": ("vla", RTN_GROUP, False), "rtn-group-vla-lora": ("vla", RTN_GROUP, True),
})


def _train_step(policy, obs, actions) -> None:
    """One Adam step on the BC loss: the trained values (weights, LSQ steps, adapters) move off their init."""
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=1e-2)
    policy.train()
    out = policy(obs, actions) if policy.teacher_forced else policy(obs)
    policy.head.nll(out, actions).mean().backward()
    opt.step()
    policy.eval()


def _state(kind: str, q, finetuned: bool):
    """(policy, its recipe, observations, actions) as the stages leave them."""
    torch.manual_seed(0)
    cfg = _tiny(kind)
    demos, shape = _demos(kind, cfg)
    policy = make_policy(cfg, shape, A)
    policy.fit_data_stats(demos, cfg)
    obs, actions = _obs(demos, np.arange(6)), torch.as_tensor(policy.action_targets(demos)[:6])
    _train_step(policy, obs, actions)           # BatchNorm statistics and weights off their init
    steps = []
    if q is not None:
        h = handler(q.name)
        policy = h.ptq(policy, q, Calibration(obs, actions), {})
        steps.append(quantize_step(q))
        if finetuned:
            policy = h.prepare_finetune(policy, q)
            steps.append(finetune_step(q))
            _train_step(policy, obs, actions)
    return policy.eval(), demo_recipe(cfg, demos, steps), obs, actions


def _outputs(policy, obs, actions):
    with torch.no_grad():
        return policy(obs, actions) if policy.teacher_forced else policy(obs), policy.act(obs)


def assert_same(loaded, policy, obs, actions) -> None:
    assert type(loaded) is type(policy)
    a, b = loaded.state_dict(), policy.state_dict()
    assert list(a) == list(b)
    for k in b:
        assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k
    assert extra_state(loaded) == extra_state(policy)   # the vocabulary, LSQ signs
    assert [(n, p.requires_grad) for n, p in loaded.named_parameters()] == \
        [(n, p.requires_grad) for n, p in policy.named_parameters()]
    assert [m.training for m in loaded.modules()] == [m.training for m in policy.modules()]
    for x, y in zip(_outputs(loaded, obs, actions), _outputs(policy, obs, actions)):
        for u, v in zip(*(t if isinstance(t, tuple) else (t,) for t in (x, y))):   # a flow's FlowOut too
            assert torch.equal(u, v)


@pytest.mark.parametrize("case", list(CASES))
def test_a_saved_policy_loads_bit_identical(case, tmp_path):
    policy, recipe, obs, actions = _state(*CASES[case])
    f = tmp_path / "policy.pt"
    save_policy(policy, f, recipe)
    raw = torch.load(f, weights_only=True)          # no class to unpickle
    assert raw["format"] == FORMAT and raw["recipe"]["policy"]["kind"] == CASES[case][0]
    rng = torch.get_rng_state()
    loaded = load_policy(f)
    assert torch.equal(torch.get_rng_state(), rng)   # rebuilding draws no random numbers a stage would see
    assert_same(loaded, policy, obs, actions)


def test_the_vla_vocabulary_and_lsq_signs_travel_beside_the_state_dict():
    vla, *_ = _state("vla", None, False)
    state = extra_state(vla)[""]
    assert state["instruction_vocab"] == vla.instruction_tokenizer.itos and "drawer" in state["instruction_vocab"]
    mlp, *_ = _state("mlp", W4A4, False)
    signs = {k: v["signed"] for k, v in extra_state(mlp).items() if k.endswith(".aq")}
    assert signs and not all(signs.values())        # after a ReLU the unsigned range, read off calibration
    assert all(torch.is_tensor(v) for v in mlp.state_dict().values())   # what torch.onnx.export traces


@pytest.mark.parametrize("case", ["fp-vla", "rtn_lsq-cilrs-lsq-finetuned", "quarot-rtn-vla-lora"])
def test_a_legacy_pickle_still_loads(case, tmp_path):
    policy, _, obs, actions = _state(*CASES[case])
    torch.save(policy, tmp_path / "policy.pt")         # what the stages wrote before
    assert_same(load_policy(tmp_path / "policy.pt"), policy, obs, actions)


def test_a_checkpoint_outlives_a_class_the_pickle_cannot_find(tmp_path, monkeypatch):
    policy, recipe, obs, actions = _state("mlp", W4A4, True)
    save_policy(policy, tmp_path / "new.pt", recipe)
    torch.save(policy, tmp_path / "old.pt")
    cls = type(policy)
    monkeypatch.delattr(sys.modules[cls.__module__], cls.__name__)     # the class moved or was renamed
    with pytest.raises(AttributeError):
        torch.load(tmp_path / "old.pt", weights_only=False)
    assert_same(load_policy(tmp_path / "new.pt"), policy, obs, actions)   # the registry finds it by kind


def test_a_checkpoint_gets_what_a_changed_constructor_sets(tmp_path, monkeypatch):
    """An attribute the class's __init__ sets since the file was written: a pickle never runs __init__."""
    policy, recipe, obs, actions = _state("cilrs", None, False)
    save_policy(policy, tmp_path / "new.pt", recipe)
    torch.save(policy, tmp_path / "old.pt")
    cls, init = type(policy), type(policy).__init__

    def new_init(self, *args, **kwargs):
        init(self, *args, **kwargs)
        self.new_setting = 1.0
    monkeypatch.setattr(cls, "__init__", new_init)
    assert not hasattr(torch.load(tmp_path / "old.pt", weights_only=False), "new_setting")
    assert load_policy(tmp_path / "new.pt").new_setting == 1.0


def test_a_recipe_that_no_longer_fits_names_the_file_and_the_fix(tmp_path):
    policy, recipe, *_ = _state("mlp", W4A4, False)
    recipe["policy"]["hidden"] = [8]                  # the layout the state_dict fits is gone
    save_policy(policy, tmp_path / "policy.pt", recipe)
    with pytest.raises(UserError, match=r"policy\.pt: the policy cannot be rebuilt.*rerun the stage"):
        load_policy(tmp_path / "policy.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(UserError, match=r"other\.pt: not a policy checkpoint"):
        load_policy(tmp_path / "other.pt")


def test_a_fine_tuned_policy_with_its_own_first_layer_bits_loads_with_them(tiny, tmp_path):
    """``quantizer.first_bits`` through the pipeline: the fine-tuned policy on disk has an 8-bit first layer
    and the table's bits elsewhere."""
    from sqil_exp import pipeline
    from sqil_exp.checkpoint import load_policy
    from sqil_exp.quant import QuantLinear

    cfg = tiny("method=qat", "seed=61", "quantizer.first_bits=8")   # its own seed: other tests look up theirs in the shared cache
    pipeline.run(cfg, tmp_path / "run")
    policy = load_policy(tmp_path / "run" / "stages" / "finetune" / "policy.pt").eval()
    layers = [m for m in policy.modules() if isinstance(m, QuantLinear)]
    assert layers[0].wq.bits == 8 and layers[0].aq.bits == 8
    assert all(m.wq.bits == cfg.quantizer.weight_bits for m in layers[1:])
    assert len({m.wq.bits for m in layers[1:]}) == 1 and cfg.quantizer.weight_bits != 8

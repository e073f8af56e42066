"""Every option of the groups that build objects builds a working object."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from sqil_exp.config import to_typed
from sqil_exp.demos import Demos, encode_instruction
from sqil_exp.domains import ImageSpec, ObsSpec, make_env
from sqil_exp.policies import make_policy
from sqil_exp.quant import QuantLinear, quantize_
from sqil_exp.saliency import make_perturbation, position_scores

from .conftest import compose_cfg
from .test_config import DOMAIN_CONTEXT, _options

IMAGE_PERTURBATIONS = ("blur", "mean", "noise")


def _compose(option: str, *extra: str):
    value = option.partition("=")[2]
    context = [o for prefix, more in DOMAIN_CONTEXT.items() if value.startswith(prefix) for o in more]
    return to_typed(compose_cfg([option, *context, *extra]))


def _image_obs(n: int) -> dict:
    g = torch.Generator().manual_seed(0)
    return {"image": torch.randint(0, 255, (n, 4, 128, 64), dtype=torch.uint8, generator=g),
            "speed": torch.rand(n, 1, generator=g) * 30, "command": torch.randint(0, 3, (n,), generator=g)}


@pytest.mark.parametrize("option", _options("env"))
def test_every_env_is_a_real_simulator_that_steps(option):
    cfg = _compose(f"env={option}")
    env = make_env(cfg.env, seed=0)
    obs, _ = env.reset(seed=0)
    obs2, r, term, trunc, _ = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs) and env.observation_space.contains(obs2) and np.isfinite(r)
    if isinstance(obs, dict):
        assert any(not np.allclose(obs[k], obs2[k]) for k in obs)
    else:
        assert not np.allclose(obs, obs2)


@pytest.mark.parametrize("option", _options("policy"))
def test_every_policy_acts_on_its_domains_observations(option):
    cfg = _compose(f"policy={option}")
    act_dim = 7 if hasattr(cfg.policy, "cameras") else 2           # the LIBERO policies: 7-D actions
    if cfg.policy.kind == "cilrs":
        pi, obs = make_policy(cfg.policy, {"image": (4, 128, 64)}, 2), _image_obs(3)
    elif hasattr(cfg.policy, "cameras"):                           # the token VLA and the flow policy
        sizes = {"ee_pos": 3, "ee_ori": 3, "gripper_states": 2}          # LIBERO's proprioception
        shapes = {**{k: (128, 128, 3) for k in cfg.policy.cameras}, **{k: (d,) for k, d in sizes.items()}}
        pi = make_policy(cfg.policy, shapes, act_dim)
        rng = np.random.default_rng(0)
        text = np.stack([encode_instruction("pick up the bowl and place it on the plate")] * 64)
        demo_obs = {k: rng.normal(size=(64, d)).astype(np.float32) for k, d in sizes.items()}
        demo_obs.update({k: rng.integers(0, 256, (64, 128, 128, 3), dtype=np.uint8) for k in cfg.policy.cameras})
        demo_obs["instruction"] = text
        pi.fit_data_stats(Demos(obs=demo_obs, actions=rng.uniform(-1, 1, (64, 7)).astype(np.float32),
                                episode=np.zeros(64, int), t=np.arange(64), returns=np.zeros(64)), cfg.policy)
        obs = {k: torch.randint(0, 255, (3, 128, 128, 3), dtype=torch.uint8) for k in cfg.policy.cameras}
        obs.update({k: torch.randn(3, d) for k, d in sizes.items()})
        obs["instruction"] = torch.as_tensor(text[:3])              # the pipeline's per-step UTF-8 bytes
    else:
        pi, obs = make_policy(cfg.policy, 5, 2), torch.randn(3, 5)
    assert pi.act(obs).shape == (3, act_dim) and torch.isfinite(pi.act(obs)).all()


@pytest.mark.parametrize("std", ["fixed", "learned", "state"])
def test_every_policy_head_gives_a_distribution(std):
    cfg = to_typed(compose_cfg([f"policy.std={std}"]))
    pi = make_policy(cfg.policy, 5, 2)
    out = pi(torch.randn(7, 5))
    mean, log_std = pi.head.split(out)
    assert mean.shape == log_std.shape == (7, 2)
    if std == "fixed":
        assert torch.all(log_std == 0) and not any(p is pi.log_std for p in pi.parameters())
    if std == "learned":
        assert torch.all(log_std == log_std[0])        # one std per action dimension, shared by states


@pytest.mark.parametrize("option", _options("quantizer"))
def test_every_quantizer_quantizes_the_policy(option):
    cfg = to_typed(compose_cfg([f"quantizer={option}"]))
    pi = make_policy(cfg.policy, 5, 2)
    q = quantize_(pi, cfg.quantizer, torch.randn(64, 5))
    layers = [m for m in q.modules() if isinstance(m, QuantLinear)]
    assert layers and all(m.wq.bits == cfg.quantizer.weight_bits for m in layers)
    assert all((m.aq is None) == (cfg.quantizer.act_bits is None) for m in layers)
    assert torch.isfinite(q.act(torch.randn(3, 5))).all()


@pytest.mark.parametrize("option", _options("saliency"))
def test_every_saliency_option_scores_states(option):
    if option in IMAGE_PERTURBATIONS:
        cfg = _compose(f"saliency={option}", "policy=cilrs")
        obs = _image_obs(4)
        pi = make_policy(cfg.policy, {"image": (4, 128, 64)}, 2).eval()
        positions = cfg.saliency.grid ** 2
        data = {k: v.numpy() for k, v in obs.items()}
        spec = ObsSpec((ImageSpec("image"),))          # stacked frames (C, H, W), as the driving domain's
    else:
        cfg = _compose(f"saliency={option}")
        data = np.random.default_rng(0).normal(size=(32, 5)).astype(np.float32)
        obs, pi, positions, spec = torch.as_tensor(data), make_policy(cfg.policy, 5, 2), 5, None
    s = position_scores(pi.act, obs, make_perturbation(cfg.saliency, data, spec), torch.Generator().manual_seed(0))
    assert s.shape == (len(s), positions) and torch.all(s >= 0) and s.sum() > 0


@pytest.mark.parametrize("option", ["cpu", "dmc", "paper"])
def test_cpu_trainers_build_a_lightning_trainer(option, tmp_path):
    import lightning as L

    t = to_typed(compose_cfg([f"trainer={option}"])).trainer
    trainer = L.Trainer(accelerator=t.accelerator, devices=t.devices, strategy=t.strategy, precision=t.precision,
                        max_steps=1, logger=False, enable_checkpointing=False, default_root_dir=tmp_path)
    assert trainer.max_steps == 1


@pytest.mark.parametrize("option", ["gpu", "ddp"])
def test_gpu_trainers_ask_lightning_for_accelerators(option):
    t = to_typed(compose_cfg([f"trainer={option}"])).trainer
    assert t.accelerator == "gpu" and (t.strategy == "ddp") == (option == "ddp")

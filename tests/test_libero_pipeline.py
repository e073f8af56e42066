"""The manipulation chain on the real LIBERO simulator at tiny budgets: scripted demos in LIBERO's
layout -> a tiny VLA -> SIS on camera patches -> AWQ INT4 -> QLoRA SQIL -> evaluation from the
suite's fixed initial states."""
from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from sqil_exp import pipeline
from sqil_exp.config import to_typed
from sqil_exp.checkpoint import load_policy
from sqil_exp.quant.awq import WeightOnlyQuantLinear
from sqil_exp.quant.lora import LoraLinear

from .conftest import compose_cfg

TINY_LIBERO = ["+experiment=libero_awq", "env.tasks=[0]", "env.image_size=32", "demos.episodes=1",
               "demos.workers=1", "expert.eval_episodes=1", "policy.size=tiny", "quantizer.group_size=32",
               "quantizer.calib_samples=16", "quantizer.lora_rank=4", "trainer.fp.steps=6",
               "trainer.finetune.steps=4", "trainer.fp.batch_size=4", "trainer.finetune.batch_size=4",
               "trainer.checkpoint_every=2", "trainer.progress_bar=false", "saliency.grid=2",
               "saliency.every_k=40", "eval.episodes=1", "eval.workers=1", "eval.references=false",
               "trainer.threads=1"]


def test_tiny_libero_chain_runs_every_stage(tmp_path):
    cfg = to_typed(compose_cfg(TINY_LIBERO + ["method=sqil", f"cache_dir={tmp_path}"]))
    m = pipeline.run(cfg, tmp_path / "run")
    assert m["computed"] == ["expert", "demos", "fp", "saliency", "quantize", "finetune", "evaluate"]
    stages = tmp_path / "run" / "stages"
    (task_file,) = (stages / "demos" / "demos").glob("*.hdf5")              # LIBERO's one file per task
    with h5py.File(task_file) as f:
        info = json.loads(f["data"].attrs["problem_info"])
        assert info["language_instruction"] and "agentview_rgb" in f["data/demo_0/obs"]
        assert f["data/demo_0/rewards"][-1] == 1.0                            # kept: a successful demo
    student = load_policy(stages / "finetune" / "policy.pt")
    lora = [m for m in student.modules() if isinstance(m, LoraLinear)]
    assert lora and all(isinstance(m.base, WeightOnlyQuantLinear) for m in lora)
    assert m["evaluate.0.episodes"] == 1 and 0.0 <= m["evaluate.success_rate"] <= 1.0
    (row,) = [json.loads(x) for x in (stages / "evaluate" / "episodes.jsonl").read_text().splitlines()]
    assert row["ok"] and row["condition"] == "0" and row["length"] <= 280


@pytest.mark.slow
def test_noisy_libero_demos_execute_the_noise_and_record_the_experts_action(tmp_path, monkeypatch):
    """DART on LIBERO: the env steps the expert's action plus OU noise, the demo stores the expert's
    (~40 s of a scripted episode: `pytest -m slow`)."""
    from sqil_exp.domains import libero_suite

    executed = []
    step = libero_suite.LiberoTask.step
    monkeypatch.setattr(libero_suite.LiberoTask, "step", lambda self, a: (executed.append(a.copy()), step(self, a))[1])
    sigma = [0.2, 0.2, 0.2, 0.02, 0.02, 0.02, 0.0]
    cfg = to_typed(compose_cfg(TINY_LIBERO + [f"demos.action_noise={sigma}"]))
    (job,) = libero_suite.task_jobs(cfg, tmp_path)
    libero_suite._record_task(job)                                            # in this process: steps seen
    (task_file,) = tmp_path.glob("*.hdf5")
    with h5py.File(task_file) as f:
        recorded, rewards = f["data/demo_0/actions"][:], f["data/demo_0/rewards"][:]
    assert rewards[-1] == 1.0 and len(executed) >= len(recorded)              # the noisy demo still succeeded
    diff = np.stack(executed[-len(recorded):]) - recorded
    assert 0.1 < float(diff[:, 0].std()) < 0.3                                # the noise moved the arm...
    assert float(np.abs(diff[:, 6]).max()) == 0.0                              # ...but never the gripper


def test_libero_demo_noise_needs_one_std_per_action_dimension(tmp_path):
    import pytest

    from sqil_exp.domains import libero_suite

    cfg = to_typed(compose_cfg(TINY_LIBERO + ["demos.action_noise=[0.1,0.1]"]))
    with pytest.raises(ValueError, match="demos.action_noise: LIBERO actions have 7 dimensions"):
        libero_suite.task_jobs(cfg, tmp_path)


@pytest.mark.slow
def test_the_flow_policy_runs_the_same_chain_with_a_quantized_action_expert(tmp_path):
    """policy=flow through every stage on LIBERO: the prefix decoder and the action expert quantized
    (AWQ) and fine-tuned with QLoRA under SQIL, episodes playing 2 actions of each chunk."""
    cfg = to_typed(compose_cfg(TINY_LIBERO + ["policy=flow", "policy.size=tiny", "policy.expert_width=32",
                                              "policy.horizon=4", "policy.execute=2", "policy.integration_steps=2", "saliency.score=action",
                                              "trainer.log_every=2", "method=sqil", f"cache_dir={tmp_path}"]))
    m = pipeline.run(cfg, tmp_path / "run")
    assert m["computed"] == ["expert", "demos", "fp", "saliency", "quantize", "finetune", "evaluate"]
    student = load_policy(tmp_path / "run" / "stages" / "finetune" / "policy.pt")
    lora = {n for n, m in student.named_modules() if isinstance(m, LoraLinear)}
    assert any(n.startswith("expert.layers.") for n in lora) and any(n.startswith("decoder.layers.") for n in lora)
    assert m["finetune.final_grad_ratio"] > 0 and 0.0 <= m["evaluate.success_rate"] <= 1.0

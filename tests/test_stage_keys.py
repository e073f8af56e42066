"""The cache keys of existing stages, pinned: a refactor that changed one would recompute (or orphan)
every cached expert, demo set, policy and evaluation downstream of it.

The values are the keys at commit 0c6337c. A deliberate change of a stage's config (a new keyed field,
a new default) updates its row here, in the same commit, and says so in the README.
"""
from __future__ import annotations

import pytest

from sqil_exp.config import to_typed
from sqil_exp.pipeline import plan

from .conftest import compose_cfg

PINNED = {
    "smoke, sqil": (["+experiment=smoke"], {
        "expert": "1813ef4c6541f129", "demos": "661dcdb5a2813f97", "fp": "c55715ad54be07d4",
        "saliency": "447251e303a81e85", "quantize": "0afafab53ce21140", "finetune": "86010994fd0b56af",
        "evaluate": "e525444ee87c27ab", "evaluate_fp": "4ec745b8ec142b4c", "evaluate_quantize": "884089d0714de1cf"}),
    # eval.episodes, expert and the fine-tune's steps: the protocol these keys were pinned at (the defaults are
    # 50, lean_sac and 10000 since)
    "dmc walker, lppd, seed 1": (["+experiment=dmc_w4a4", "env=dmc/walker_stand", "method=lppd", "seed=1",
                                  "eval.episodes=10", "expert=sac", "trainer.finetune.steps=3000"], {
        "expert": "6e0fe077ad7a2e20", "demos": "333a3f8d6f2b52bf", "fp": "739275793c746df0",
        "quantize": "0860339bc0b3a06f", "finetune": "05f0408e478ebb85", "evaluate": "12c2384996c343a6",
        "evaluate_fp": "b63a4e122529a487", "evaluate_quantize": "25c1d3139e36a589"}),
    # the pinned protocol: one train layout, 80 demos, 3000 FP steps, no augmentation (the defaults are the
    # four-layout recipe with the photometric jitter since)
    "driving, qat": (["+experiment=highway_w4a4", "method=qat", "eval.episodes=10", "env=highway/nocrash_dense",
                      "demos.episodes=80", "trainer.fp.steps=3000", "expert.conditions=[]",
                      "trainer.fp.augment_photometric=0", "trainer.finetune.augment_photometric=0"], {
        "expert": "d337a2ecf363e6a3", "demos": "ea2bfb5f2d7e475b", "fp": "cabd2071571d1f21",
        "quantize": "ea786eebd4de45b5", "finetune": "f250f2655836e028", "evaluate": "99583c8a76c59047",
        "evaluate_fp": "6cb3abbd080fedd2", "evaluate_quantize": "578dc6cc61944f48"}),
    "libero awq, sqil": (["+experiment=libero_awq", "method=sqil", "demos.episodes=10"], {   # the pinned protocol
        "expert": "0df1dfa009989b84", "demos": "1b0025f98af4d6f5", "fp": "2485bd2fb4f5a2c4",
        "saliency": "20e5a1680903b7cb", "quantize": "5cdd6f51ecbdf805", "finetune": "050f3ca17fd0915a",
        "evaluate": "e8e9a9be98f2f2da", "evaluate_fp": "b5074692dcef55af", "evaluate_quantize": "697aee53bc0b9582"}),
    "libero quarot, qat": (["+experiment=libero_quarot", "method=qat", "demos.episodes=10"], {
        "expert": "0df1dfa009989b84", "demos": "1b0025f98af4d6f5", "fp": "2485bd2fb4f5a2c4",
        "quantize": "896d16b3df49029b", "finetune": "8c8e6754dbb77de3", "evaluate": "66189a815d9711df",
        "evaluate_fp": "b5074692dcef55af", "evaluate_quantize": "e1a54a0e283f19ea"}),
    "libero awq w3, ptq": (["+experiment=libero_awq_w3", "method=ptq", "demos.episodes=10"], {
        "expert": "0df1dfa009989b84", "demos": "1b0025f98af4d6f5", "fp": "2485bd2fb4f5a2c4",
        "quantize": "892adab6f0978937", "evaluate": "395b23c266ab7e24", "evaluate_fp": "b5074692dcef55af"}),
}


@pytest.mark.parametrize("case", list(PINNED))
def test_stage_keys_are_unchanged(case):
    overrides, keys = PINNED[case]
    assert plan(to_typed(compose_cfg(overrides))) == keys


def test_a_new_method_field_enters_the_fine_tune_key(tiny):
    """The fine-tune key is derived from the method config: any objective setting moves it."""
    base = plan(tiny("method=sqil"))
    assert plan(tiny("method=sqil", "method.beta=3"))["finetune"] != base["finetune"]
    assert plan(tiny("method=sqil", "method.distance=kl"))["finetune"] != base["finetune"]
    assert plan(tiny("method=sqil", "method.beta=3"))["fp"] == base["fp"]


def test_beta_and_p_enter_the_fine_tune_key_only_where_the_sis_weighting_reads_them(tiny):
    lppd = plan(tiny("method=lppd"))                     # uniform weights: beta and p are not read
    assert plan(tiny("method=lppd", "method.beta=4", "method.p=0.3"))["finetune"] == lppd["finetune"]
    assert plan(tiny("method=qrd", "method.beta=4"))["finetune"] != plan(tiny("method=qrd"))["finetune"]


def test_a_tasks_n_step_default_is_the_expert_override_under_the_same_key():
    """Hopper-stand's ``env.expert_n_step`` reaches ``expert.n_step``, and its expert keeps the key the
    ``expert.n_step=3`` override gave it (the task field itself is not keyed); a task without it is 1-step."""
    unshaped = ["env.expert_steps=500000", "env.expert_stand_margin=0", "env.expert_stand_margin_decay=null"]
    hopper = to_typed(compose_cfg(["+experiment=dmc_w4a4", "env=dmc/hopper_stand", *unshaped]))
    override = to_typed(compose_cfg(["+experiment=dmc_w4a4", "env=dmc/hopper_stand", *unshaped, "env.expert_n_step=1",
                                     "expert.n_step=3"]))
    one_step = to_typed(compose_cfg(["+experiment=dmc_w4a4", "env=dmc/hopper_stand", *unshaped, "env.expert_n_step=1"]))
    assert hopper.expert.n_step == 3 and one_step.expert.n_step == 1
    assert plan(hopper)["expert"] == plan(override)["expert"] == "9896d356d1a9763e"
    assert plan(one_step)["expert"] != plan(hopper)["expert"]
    assert to_typed(compose_cfg(["+experiment=dmc_w4a4", "env=dmc/walker_stand"])).expert.n_step == 1


def test_hopper_stands_default_expert_is_the_decaying_margin_run_under_the_key_its_overrides_gave_it():
    """The task's stand margin and its decay reach the expert's keyed fields; the default is the expert the
    overrides trained (stopped at its target at 550k of its 1M steps), and walker-stand has no margin."""
    hopper = to_typed(compose_cfg(["+experiment=dmc_w4a4", "env=dmc/hopper_stand"]))
    override = to_typed(compose_cfg(["+experiment=dmc_w4a4", "env=dmc/hopper_stand", "env.expert_stand_margin=0",
                                     "env.expert_stand_margin_decay=null", "expert.stand_margin=0.6",
                                     "expert.stand_margin_decay=[150000,350000]"]))
    assert hopper.expert.stand_margin == 0.6 and hopper.expert.stand_margin_decay == [150000, 350000]
    assert plan(hopper)["expert"] == plan(override)["expert"] == "2a14227555555a6f"
    walker = to_typed(compose_cfg(["+experiment=dmc_w4a4", "env=dmc/walker_stand"]))
    assert walker.expert.stand_margin == 0 and walker.expert.stand_margin_decay is None


def test_a_visiting_fine_tune_keeps_the_key_its_report_was_made_under():
    """``reports/dmc_w4a4_visits_max_heldout.*``'s cheetah seed-5 SQIL + 3 visit rounds: the fine-tune
    stage its run folder names; a change to how the visits enter the key would orphan it."""
    cfg = to_typed(compose_cfg(["+experiment=dmc_w4a4", "env=dmc/cheetah_run", "method=sqil", "seed=5",
                                "method.visit_rounds=3"]))
    assert plan(cfg)["finetune"] == "934d93d2fd611935"


def test_the_visits_row_is_sqil_with_three_visit_rounds_under_a_label():
    """``method=sqil_visits`` (the DMC tables' row beside SQIL) names the stages of
    ``method=sqil method.visit_rounds=3``: its name is a label, so those runs' cache serves the row."""
    row = to_typed(compose_cfg(["+experiment=dmc_w4a4", "env=dmc/cheetah_run", "method=sqil_visits", "seed=5"]))
    assert row.method.name == "sqil_visits" and row.method.visit_rounds == 3
    assert plan(row)["finetune"] == "934d93d2fd611935"


def test_the_driving_fp_default_is_the_jittered_policy_its_rule_adopted():
    """``reports/driving_photometric.md``'s seed-3 jittered FP policy is the default's, under the key the
    override gave it; a fine-tune trains on the same jittered images."""
    default = to_typed(compose_cfg(["+experiment=highway_w4a4", "method=qat", "seed=3"]))
    override = to_typed(compose_cfg(["+experiment=highway_w4a4", "method=qat", "seed=3", "trainer.fp.augment_photometric=1",
                                     "eval.first_episode=1000", "eval.episodes=25"]))
    assert default.trainer.fp.augment_photometric == default.trainer.finetune.augment_photometric == 1
    assert plan(default)["fp"] == plan(override)["fp"] == "88785d99069e7163"


def test_the_thread_count_names_no_stage_and_no_run_folder():
    """``trainer.threads`` sets how fast a run goes, not what it computes: two runs at different counts
    share every cached stage, and a sweep given ``trainer.threads=1`` keeps its run folders' names."""
    from sqil_exp.config import compose

    base = ["+experiment=libero_awq", "method=sqil", "demos.episodes=10"]      # the LIBERO default is 2 threads
    assert plan(to_typed(compose_cfg(base))) == plan(to_typed(compose_cfg([*base, "trainer.threads=1"])))
    hydra = compose(["experiment=libero_awq"], hydra_node=True)
    assert "trainer.threads" in hydra.hydra.job.config.override_dirname.exclude_keys


def test_a_run_that_quantizes_nothing_evaluates_its_ptq_policy_as_its_fp_policy():
    """``quantizer=none`` passes the FP policy through PTQ: the run's PTQ evaluation is its FP evaluation,
    one stage, not the same episodes played twice; a quantizing run's stay apart, under their keys."""
    base = ["+experiment=highway_w4a4", "method=qat", "seed=0"]
    none = plan(to_typed(compose_cfg([*base, "quantizer=none"])))
    w4a4 = plan(to_typed(compose_cfg(base)))
    assert none["evaluate_quantize"] == none["evaluate_fp"] == w4a4["evaluate_fp"]
    assert w4a4["evaluate_quantize"] not in (w4a4["evaluate_fp"], none["evaluate_quantize"])

"""The compact VLA (OpenVLA's shape): its tokenizers, its causal teacher forcing, its KV-cache decoding."""
from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from sqil_exp.policies.tokenizers import ActionTokenizer, InstructionTokenizer
from sqil_exp.policies.vla import CompactVLA, make_compact_vla

CAMERAS = ["agentview_rgb", "eye_in_hand_rgb"]
INSTRUCTIONS = ["pick up the black bowl and place it on the plate", "Put the mug on the plate.",
                "open the top drawer of the cabinet"]


def tiny_vla(seed: int = 0) -> CompactVLA:
    torch.manual_seed(seed)
    policy = make_compact_vla("tiny", CAMERAS)          # 2 cameras x 4 patches, 2 decoder layers of width 64
    actions = np.random.default_rng(seed).normal(size=(500, 7))
    policy.set_tokenizers(actions, INSTRUCTIONS)
    return policy.eval()


def batch(policy: CompactVLA, b: int = 4, seed: int = 0) -> tuple[dict, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    s = policy.vision.image_size
    obs = {cam: torch.randint(0, 256, (b, s, s, 3), dtype=torch.uint8, generator=g) for cam in CAMERAS}
    obs["instruction"] = policy.encode_instructions([INSTRUCTIONS[i % 3] for i in range(b)])
    return obs, torch.randn(b, 7, generator=g)


# ----------------------------------------------------------------------------- tokenizers
def test_action_tokenizer_round_trips_bin_centres_and_clips_outside_the_quantiles():
    rng = np.random.default_rng(0)
    data = rng.uniform(-3, 5, size=(10_000, 7)) * np.arange(1, 8)
    tok = ActionTokenizer(7, 256).fit(data)
    q01, q99 = np.quantile(data, [0.01, 0.99], axis=0)
    assert np.allclose(tok.q_low.numpy(), q01, rtol=1e-5) and np.allclose(tok.q_high.numpy(), q99, rtol=1e-5)

    every_bin = torch.arange(256)[:, None].expand(256, 7)
    centres = tok.decode(every_bin)
    assert torch.equal(tok.encode(centres), every_bin)                     # each centre lands in its own bin
    width = (tok.q_high - tok.q_low) / 256                                  # one bin (2 / 256 normalised) in action units
    assert torch.allclose(centres[1:] - centres[:-1], width.expand(255, 7), rtol=1e-3)

    far = torch.stack([tok.q_low - 10, tok.q_high + 10])
    assert torch.equal(tok.encode(far), torch.tensor([[0] * 7, [255] * 7]))    # clipped to the end bins
    inside = torch.as_tensor(data[:100], dtype=torch.float32)
    inside = torch.maximum(torch.minimum(inside, tok.q_high), tok.q_low)
    assert ((tok.decode(tok.encode(inside)) - inside).abs() <= width / 2 * 1.001).all()   # within half a bin


def test_instruction_tokenizer_lowercases_splits_punctuation_and_maps_unseen_words_to_unk():
    tok = InstructionTokenizer().fit(INSTRUCTIONS)
    ids, mask = tok.encode(["Put the MUG on the plate.", "grab the mug"], max_len=10)
    assert ids.shape == mask.shape == (2, 10) and ids.dtype == torch.long
    assert ids[0, 0] == tok.bos_id and ids[1, 0] == tok.bos_id
    assert tok.decode(ids[:1]) == ["put the mug on the plate ."]
    assert ids[1, 1] == tok.unk_id                                         # "grab" was never seen
    assert ids[1, 2] == tok.stoi["the"] and ids[1, 3] == tok.stoi["mug"]
    assert mask.sum(1).tolist() == [8, 4] and (ids[~mask] == tok.pad_id).all()
    long_ids, _ = tok.encode(["the " * 30], max_len=6)
    assert long_ids.shape == (1, 6) and (long_ids[0, 1:] == tok.stoi["the"]).all()   # truncated
    assert len(InstructionTokenizer(max_vocab=5).fit(INSTRUCTIONS)) == 5               # capped: rare words -> UNK


# ----------------------------------------------------------------------------- the policy
def test_teacher_forced_logits_at_t_do_not_depend_on_action_tokens_from_t_on():
    policy = tiny_vla()
    obs, actions = batch(policy)
    with torch.no_grad():
        logits = policy(obs, actions)
        assert logits.shape == (4, 7, 256)
        for t in range(7):
            changed = actions.clone()
            changed[:, t:] = -changed[:, t:] + 0.7                           # other tokens at t, t+1, ...
            assert (policy.action_tokenizer.encode(changed)[:, t:] != policy.action_tokenizer.encode(actions)[:, t:]).any()
            other = policy(obs, changed)
            assert torch.allclose(other[:, : t + 1], logits[:, : t + 1], atol=1e-5)   # positions 0..t see tokens < t
            if t < 6:
                assert not torch.allclose(other[:, t + 1:], logits[:, t + 1:], atol=1e-5)


def test_kv_cache_decoding_equals_decoding_without_cache_and_teacher_forcing():
    policy = tiny_vla()
    obs, _ = batch(policy, b=5)
    with torch.no_grad():
        cached = policy.act_tokens(obs, use_cache=True)
        recomputed = policy.act_tokens(obs, use_cache=False)
        assert torch.equal(cached, recomputed)
        actions = policy.act(obs)
        assert actions.shape == (5, 7) and torch.equal(actions, policy.action_tokenizer.decode(cached))
        # teacher forcing on the greedy actions gives back the same greedy tokens at every position
        assert torch.equal(policy(obs, actions).argmax(-1), cached)


def test_instruction_as_strings_equals_token_ids():
    policy = tiny_vla()
    obs, actions = batch(policy, b=3)
    as_text = {**obs, "instruction": [INSTRUCTIONS[i] for i in range(3)]}
    with torch.no_grad():
        assert torch.equal(policy(obs, actions), policy(as_text, actions))


def test_padding_changes_nothing_positions_count_real_tokens_only():
    policy = tiny_vla()
    obs, actions = batch(policy)
    obs["instruction"] = policy.encode_instructions(["pick up the bowl", "open the drawer", "put the mug on it", "open"])
    assert (obs["instruction"] == 0).sum(1).tolist() == [3, 4, 2, 6]
    padded = {**obs, "instruction": torch.cat([obs["instruction"], torch.zeros(4, 5, dtype=torch.long)], 1)}
    one = {k: v[3:] for k, v in obs.items()}                   # alone in its batch: its padding is dropped
    with torch.no_grad():
        logits = policy(obs, actions)
        assert torch.allclose(policy(padded, actions), logits, atol=1e-5)
        assert torch.allclose(policy(one, actions[3:]), logits[3:], atol=1e-5)
        assert torch.equal(policy.act_tokens(padded), policy.act_tokens(obs))


def test_torch_save_of_the_whole_policy_round_trips_with_its_tokenizers():
    policy = tiny_vla()
    obs, _ = batch(policy)
    buf = io.BytesIO()
    torch.save(policy, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=False)
    assert torch.equal(loaded.act(obs), policy.act(obs))
    assert torch.equal(loaded.encode_instructions(["grab the bowl"]), policy.encode_instructions(["grab the bowl"]))
    assert torch.equal(loaded.action_tokenizer.q_high, policy.action_tokenizer.q_high)


def test_head_nll_and_distances():
    policy = tiny_vla()
    obs, actions = batch(policy)
    logits = policy(obs, actions)
    nll = policy.head.nll(logits, actions)
    tokens = policy.action_tokenizer.encode(actions)
    by_hand = -logits.log_softmax(-1).gather(-1, tokens[..., None])[..., 0].sum(-1)   # summed over the 7 tokens
    assert nll.shape == (4,) and torch.allclose(nll, by_hand, atol=1e-5)
    other = logits + torch.randn_like(logits)
    for kind in ("l2", "kl", "logits_mse"):
        d = policy.head.distance(other, logits, kind)
        assert d.shape == (4,) and (d > 0).all()
        assert torch.allclose(policy.head.distance(logits, logits, kind), torch.zeros(4), atol=1e-6)
    p, q = logits.softmax(-1), other.softmax(-1)
    assert torch.allclose(policy.head.distance(other, logits, "l2"), (q - p).pow(2).sum(-1).mean(-1))
    assert torch.allclose(policy.head.distance(other, logits, "kl"), (p * (p.log() - q.log())).sum(-1).sum(-1), atol=1e-5)
    assert torch.allclose(policy.head.distance(other, logits, "logits_mse"), (other - logits).pow(2).mean((1, 2)))
    with pytest.raises(ValueError, match="unknown distance"):
        policy.head.distance(other, logits, "js")


def test_hl_gauss_targets_make_a_near_miss_cheaper_than_a_far_one():
    head = tiny_vla().head
    actions = torch.randn(4, 7, generator=torch.Generator().manual_seed(1))
    tokens = head.tokenizer.encode(actions)
    smooth = type(head)(head.tokenizer, label_sigma=2.0)
    q = smooth.soft_targets(actions)
    assert q.shape == (4, 7, head.tokenizer.bins) and torch.allclose(q.sum(-1), torch.ones(4, 7))
    assert (q.argmax(-1) - tokens).abs().max() <= 1          # the mass sits on the demo action's bin
    # logits that put all mass one bin off vs 40 bins off the demo action (away from the edges)
    mid = torch.full((1, 7), 0.0)
    t = head.tokenizer.encode(mid)[0]
    def peaked(offset):
        return torch.nn.functional.one_hot(t + offset, head.tokenizer.bins)[None].float() * 20
    assert smooth.nll(peaked(1), mid) < smooth.nll(peaked(40), mid)
    assert torch.allclose(head.nll(peaked(1), mid), head.nll(peaked(40), mid))   # one-hot: a miss is a miss
    sharp = type(head)(head.tokenizer, label_sigma=1e-3)      # a vanishing std is the one-hot cross-entropy
    logits = torch.randn(4, 7, head.tokenizer.bins)
    assert torch.allclose(sharp.nll(logits, actions), head.nll(logits, actions), atol=1e-3)
    with pytest.raises(ValueError, match="label_sigma"):
        type(head)(head.tokenizer, label_sigma=-1.0)


def test_a_few_adam_steps_of_the_token_nll_reduce_the_loss_on_a_fixed_batch():
    policy = tiny_vla().train()
    obs, actions = batch(policy, b=8)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    losses = []
    for _ in range(15):
        loss = policy.head.nll(policy(obs, actions), actions).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]


def test_quantizable_part_names_and_sizes():
    policy = tiny_vla()
    modules = dict(policy.named_modules())
    dec, vis = policy.decoder_linears(), policy.vision_linears()
    assert len(dec) == 2 * 7 and len(vis) == 1 * 4
    assert all(isinstance(modules[n], torch.nn.Linear) and modules[n].bias is None for n in dec)   # Llama: no bias
    assert policy.quant_targets("both") == vis + dec
    with pytest.raises(ValueError, match="parts"):
        policy.quant_targets("head")
    assert policy.n_tokens() == 2 * 4 + 8 + 7


def test_the_expected_action_sis_moves_with_every_patch_where_the_greedy_one_is_mostly_zero():
    """saliency.score=mean_action: the greedy decode of a token policy is piecewise constant, so most
    perturbations change no token and score exactly 0; each token's expected action moves with any change
    of its distribution, teacher-forced on the greedy tokens of the unperturbed state."""
    from sqil_exp.saliency import PatchPerturbation, position_scores

    policy = tiny_vla()
    obs, _ = batch(policy, b=3)
    greedy = policy.act(obs)
    expected = policy.expected_action(obs, greedy)
    lo, hi = policy.action_tokenizer.q_low, policy.action_tokenizer.q_high
    assert expected.shape == greedy.shape and bool(((expected >= lo) & (expected <= hi)).all())
    assert torch.equal(policy.saliency_output(obs, "mean_action")(obs), expected)
    blur = PatchPerturbation("blur", 2, CAMERAS[0], blur_sigma=3.0, channels_last=True)
    scores = position_scores(policy.saliency_output(obs, "mean_action"), obs, blur, torch.Generator().manual_seed(0))
    assert scores.shape == (3, 4) and bool((scores > 0).all())
    same = PatchPerturbation("noise", 2, CAMERAS[0], noise_scale=1e-9, channels_last=True)   # uint8: no change
    assert torch.equal(position_scores(policy.saliency_output(obs, "mean_action"), obs, same, torch.Generator()), torch.zeros(3, 4))


def _rows(obs: dict, i: int) -> dict:
    return {k: v[i:i + 1] for k, v in obs.items()}


def test_a_batched_action_is_the_batch_1_action_on_1000_states():
    """Lockstep evaluation's call: every row's tokens and action bits equal a batch-1 ``act``; the
    batch's logits stay far inside the tie margin that sends a row to decode alone."""
    policy = tiny_vla()
    worst = 0.0
    for k in range(1000 // 20):
        obs, actions = batch(policy, b=20, seed=k)
        obs["instruction"] = policy.encode_instructions([INSTRUCTIONS[(i + k) % 3] for i in range(20)])
        with torch.no_grad():
            got = policy.act_batch(obs)
            want = torch.cat([policy.act(_rows(obs, i)) for i in range(20)])
            assert torch.equal(got, want)
            logits = policy(obs, actions)
            alone = torch.cat([policy(_rows(obs, i), actions[i:i + 1]) for i in range(20)])
            worst = max(worst, float((logits - alone).abs().max()))
    assert worst < CompactVLA.TIE_MARGIN / 10, worst


def test_a_row_near_a_tie_decodes_alone(monkeypatch):
    policy = tiny_vla()
    obs, _ = batch(policy, b=6)
    alone = []
    decode = CompactVLA.act_tokens

    def spy(self, o, *a, **k):
        alone.append(len(next(iter(v for v in o.values()))))
        return decode(self, o, *a, **k)

    monkeypatch.setattr(CompactVLA, "TIE_MARGIN", float("inf"))    # every row counts as near a tie
    monkeypatch.setattr(CompactVLA, "act_tokens", spy)
    with torch.no_grad():
        got = policy.act_batch(obs)
    assert alone == [6, 1, 1, 1, 1, 1, 1]
    with torch.no_grad():
        assert torch.equal(got, torch.cat([policy.act(_rows(obs, i)) for i in range(6)]))

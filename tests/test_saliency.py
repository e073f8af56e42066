"""SIS (Eqs. 4-5), the every-k-th frame rule, the top-p selection and the alpha_t weights."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from sqil_exp.saliency import DimensionNoise, fill_forward, position_scores, state_weights, top_p_mask


class LinearPolicy(nn.Module):
    def __init__(self, w):
        super().__init__()
        self.w = torch.as_tensor(w, dtype=torch.float32)

    def act(self, obs):
        return obs @ self.w


def test_sis_is_zero_for_a_dimension_the_policy_ignores():
    w = torch.tensor([[1.0, -2.0], [0.0, 0.0], [0.5, 3.0]])      # dimension 1 has no effect on the action
    obs = torch.randn(32, 3)
    s = position_scores(LinearPolicy(w).act, obs, DimensionNoise("gaussian", torch.ones(3)),
                        torch.Generator().manual_seed(0))
    assert s.shape == (32, 3)
    assert torch.all(s[:, 1] == 0) and torch.all(s[:, 0] > 0) and torch.all(s[:, 2] > 0)


def test_sis_is_half_the_squared_action_change():
    """A linear policy moved by noise e on dimension k changes its action by e * w_k."""
    w = torch.tensor([[2.0], [1.0]])
    obs = torch.zeros(1, 2)
    gen = torch.Generator().manual_seed(3)
    pert = DimensionNoise("gaussian", torch.ones(2))
    e = pert(obs, torch.Generator().manual_seed(3))[0].diagonal()
    s = position_scores(LinearPolicy(w).act, obs, pert, gen)
    torch.testing.assert_close(s[0], 0.5 * (e * w[:, 0]) ** 2)


@pytest.mark.parametrize("kind", ["gaussian", "laplacian", "uniform"])
def test_noise_kinds_have_the_configured_scale(kind):
    pert = DimensionNoise(kind, torch.full((4,), 2.0))
    x = pert(torch.zeros(20000, 4), torch.Generator().manual_seed(0))
    diag = torch.diagonal(x, dim1=1, dim2=2)
    assert diag.std().item() == pytest.approx(2.0, rel=0.03)
    off = x.sum(1) - diag
    assert torch.all(off == 0)                                   # only position k is touched


def test_perturbation_name_is_checked():
    with pytest.raises(ValueError, match="perturbation"):
        DimensionNoise("blur", torch.ones(2))


@pytest.mark.parametrize("p", [0.1, 0.15, 0.2, 0.3])
def test_top_p_selects_exactly_p_of_the_states_even_with_ties(p):
    sis = np.repeat(np.random.default_rng(0).random(250), 4)      # every 4th frame scored: ties in fours
    mask, threshold = top_p_mask(sis, p)
    assert mask.sum() == round(p * len(sis))
    assert sis[mask].min() >= threshold >= sis[~mask].max()


def test_qrd_weight_is_exactly_beta_on_the_selected_states():
    sis = np.random.default_rng(1).random(1000)
    w = state_weights(sis, len(sis), "sis", beta=3.0, p=0.2)
    mask, _ = top_p_mask(sis, 0.2)
    assert np.all(w[mask] == 3.0) and np.all(w[~mask] == 1.0)


def test_raw_sis_weights_are_proportional_to_sis_with_mean_one():
    sis = np.array([1.0, 2.0, 3.0, 6.0])
    np.testing.assert_allclose(state_weights(sis, 4, "raw_sis", 2.0, 0.2), sis / 3.0)


def test_uniform_weights_ignore_saliency():
    assert np.all(state_weights(None, 5, "uniform", 2.0, 0.2) == 1.0)


def test_frames_between_scored_ones_reuse_the_last_score_within_an_episode():
    episode = np.array([0, 0, 0, 0, 0, 1, 1, 1])
    t = np.array([0, 1, 2, 3, 4, 0, 1, 2])
    scored = t % 2 == 0
    raw = np.array([5.0, 0, 7.0, 0, 9.0, 1.0, 0, 2.0])
    np.testing.assert_array_equal(fill_forward(raw, scored, episode), [5, 5, 7, 7, 9, 1, 1, 2])

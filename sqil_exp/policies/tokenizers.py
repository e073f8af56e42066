"""The VLA's two tokenizers: OpenVLA's 256-bin action tokenizer and a word-level instruction tokenizer.

Both are fitted from the demos (no hub download) and live inside the policy, whose checkpoint
carries them (the quantiles as buffers, the vocabulary as the VLA's ``checkpoint_extra``), so a loaded
checkpoint tokenizes the same way.

Action tokenizer (OpenVLA, Kim et al. 2024, Sec. 3.2): each action dimension is normalised to
[-1, 1] by its dataset quantiles (q01 -> -1, q99 -> +1, values outside clipped), then binned
uniformly into ``bins`` bins of width 2 / bins; a token decodes to its bin centre, mapped back
through the quantiles. (OpenVLA's own code digitises with ``linspace(-1, 1, 256)`` as edges, which
leaves 255 usable bins; here all 256 bins are used.)
"""
from __future__ import annotations

import re
from collections import Counter

import numpy as np
import torch
from torch import nn


class ActionTokenizer(nn.Module):
    """Continuous (B, A) actions <-> (B, A) long tokens in [0, bins). Quantiles are buffers (they move with ``.to``)."""

    def __init__(self, action_dim: int = 7, bins: int = 256, low_q: float = 0.01, high_q: float = 0.99):
        super().__init__()
        self.action_dim, self.bins, self.low_q, self.high_q = action_dim, bins, low_q, high_q
        self.register_buffer("q_low", -torch.ones(action_dim))
        self.register_buffer("q_high", torch.ones(action_dim))

    def fit(self, actions: np.ndarray) -> "ActionTokenizer":
        """Per-dimension q01 / q99 of the dataset's actions (N, A)."""
        a = np.asarray(actions, dtype=np.float64).reshape(-1, self.action_dim)
        lo, hi = np.quantile(a, [self.low_q, self.high_q], axis=0)
        self.q_low.copy_(torch.as_tensor(lo, dtype=torch.float32))
        self.q_high.copy_(torch.as_tensor(hi, dtype=torch.float32))
        return self

    def _span(self) -> torch.Tensor:
        return (self.q_high - self.q_low).clamp_min(1e-8)     # a constant dimension still gets a valid map

    def normalize(self, actions: torch.Tensor) -> torch.Tensor:
        """Actions -> [-1, 1] (q01 -> -1, q99 -> 1), clipped."""
        a = actions.to(self.q_low.dtype)
        return (2 * (a - self.q_low) / self._span() - 1).clamp(-1, 1)

    def bin_position(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, A) float -> (B, A) float in [0, bins]: where each action falls, in units of bins."""
        return (self.normalize(actions) + 1) / 2 * self.bins

    def encode(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, A) float -> (B, A) long bin indices."""
        return self.bin_position(actions).floor().long().clamp(0, self.bins - 1)

    def bin_centers(self) -> torch.Tensor:
        """The normalised value each token decodes to, (bins,)."""
        return -1 + (torch.arange(self.bins, device=self.q_low.device, dtype=self.q_low.dtype) + 0.5) * 2 / self.bins

    def unnormalize(self, u: torch.Tensor) -> torch.Tensor:
        """Normalised values in [-1, 1] -> actions (the inverse of :meth:`normalize` inside the quantiles)."""
        return (u + 1) / 2 * self._span() + self.q_low

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, A) long -> (B, A) float: the bin centre, mapped back through the quantiles."""
        return self.unnormalize(self.bin_centers()[tokens.long().clamp(0, self.bins - 1)])


PAD, UNK, BOS = "<pad>", "<unk>", "<bos>"
_WORD = re.compile(r"[a-z0-9]+|[^a-z0-9\s]")


class InstructionTokenizer:
    """Word-level: lower-case, split into runs of letters/digits and single punctuation marks.

    Ids: 0 = PAD, 1 = UNK, 2 = BOS, then the fitted words by decreasing frequency (ties
    alphabetical), at most ``max_vocab`` ids in all (rarer words become UNK). Every encoded
    instruction starts with BOS and is right-padded with PAD; a word never seen in ``fit`` (a
    paraphrase such as "grab") becomes UNK. A plain Python object; the VLA's ``checkpoint_extra`` saves its vocabulary.
    """

    pad_id, unk_id, bos_id = 0, 1, 2

    def __init__(self, max_vocab: int = 512):
        self.max_vocab = max_vocab
        self.itos: list[str] = [PAD, UNK, BOS]
        self.stoi: dict[str, int] = {w: i for i, w in enumerate(self.itos)}

    @staticmethod
    def words(text: str) -> list[str]:
        return _WORD.findall(text.lower())

    def fit(self, texts: list[str]) -> "InstructionTokenizer":
        counts = Counter(w for t in texts for w in self.words(t))
        ranked = sorted(counts, key=lambda w: (-counts[w], w))[: max(self.max_vocab - 3, 0)]
        self.itos = [PAD, UNK, BOS] + ranked
        self.stoi = {w: i for i, w in enumerate(self.itos)}
        return self

    def __len__(self) -> int:
        return len(self.itos)

    def encode(self, texts: list[str], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(ids (B, max_len) long, mask (B, max_len) bool: True on real tokens). Longer texts are truncated."""
        if isinstance(texts, str):
            texts = [texts]
        ids = torch.full((len(texts), max_len), self.pad_id, dtype=torch.long)
        for i, t in enumerate(texts):
            seq = [self.bos_id] + [self.stoi.get(w, self.unk_id) for w in self.words(str(t))]
            seq = seq[:max_len]
            ids[i, : len(seq)] = torch.tensor(seq, dtype=torch.long)
        return ids, ids != self.pad_id

    def decode(self, ids: torch.Tensor) -> list[str]:
        return [" ".join(self.itos[j] for j in row.tolist() if j not in (self.pad_id, self.bos_id)) for row in ids]

"""What a policy lets a quantizer touch: ``policy.quant_spec(parts)`` returns a :class:`QuantSpec`.

The quantizers in ``quant/`` know layers only by the module names a spec gives, never by the
policy's class or attribute names, so a new policy plugs in by writing its ``quant_spec``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional

from torch import nn


@dataclass(frozen=True)
class Block:
    """A block whose output MSE AWQ's search minimises and whose layers GPTQ quantizes together.

    ``real_tokens(args, kwargs)``: which tokens of one call of the block are real, a (B, S) bool
    tensor, or None for all (padding stays out of calibration statistics and search losses).
    """
    name: str
    real_tokens: Optional[Callable] = None


@dataclass(frozen=True)
class ScaleGroup:
    """AWQ: linears that read one input, and the op before them whose output channels take 1 / s.

    ``kind``: ``norm`` (its weight and bias), ``rows`` (a linear's output rows ``start`` .. ``start +
    len(s)``) or ``activation`` (the module is wrapped as act(x) / s). ``block``: a :class:`Block` name.
    """
    prev: str
    kind: str
    layers: tuple
    block: str
    start: int = 0


@dataclass(frozen=True)
class HeadRotation:
    """A per-head rotation fused into the value projection's output and the output projection's input."""
    value: str
    output: str
    heads: int
    head_dim: int


@dataclass(frozen=True)
class OnlineRotation:
    """A rotation applied online: ``module.online_rotation`` (a buffer, None until set) multiplies the
    input of ``reader``, whose weight takes the inverse."""
    module: str
    reader: str


@dataclass(frozen=True)
class Rotation:
    """QuaRot's rotation points of a residual stream of width ``dim``.

    ``norms``: (norm, readers) pairs, each norm's weight folded into its readers then set to 1;
    ``embeddings``: embedding tables written into the stream; ``writers``: linears whose output is
    added to the stream (weight and bias rotated); ``readers``: linears that read it (``lm_head``
    included); ``heads`` and ``online``: the rotations inside the blocks.
    """
    dim: int
    norms: tuple = ()
    embeddings: tuple = ()
    writers: tuple = ()
    readers: tuple = ()
    heads: tuple = ()
    online: tuple = ()


@dataclass(frozen=True)
class QuantSpec:
    """``linears``: the layers a weight-only quantizer may replace, in order; ``blocks``: the blocks that
    hold them, in module order; ``groups``: AWQ's scale groups; ``no_clip``: linears AWQ's clip search
    skips; ``rotation``: QuaRot's rotation points, None where the part is not rotation-invariant."""
    linears: list = field(default_factory=list)
    blocks: list = field(default_factory=list)
    groups: list = field(default_factory=list)
    no_clip: frozenset = frozenset()
    rotation: Optional[Rotation] = None

    def block(self, name: str) -> Block:
        return next(b for b in self.blocks if b.name == name)

    def block_of(self, layer: str) -> Optional[Block]:
        """The block that holds ``layer`` (the longest matching name), or None."""
        owners = [b for b in self.blocks if layer.startswith(b.name + ".")]
        return max(owners, key=lambda b: len(b.name)) if owners else None


def spec_of(model: nn.Module, parts: Optional[str] = None) -> QuantSpec:
    """The model's spec (its ``quant_spec(parts)``; its default parts when ``parts`` is None), or for a
    model without one, every ``nn.Linear`` and nothing else."""
    if hasattr(model, "quant_spec"):
        return model.quant_spec() if parts is None else model.quant_spec(parts)
    return QuantSpec(linears=[n for n, m in model.named_modules() if isinstance(m, nn.Linear)])

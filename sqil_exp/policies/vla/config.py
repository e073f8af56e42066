"""``policy=vla``: the compact OpenVLA-shaped policy's settings (torch-free: the config schema imports it)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, List

from ...cache import KEYED_IF_SET
from ...errors import require


@dataclass
class VlaPolicyConfig:
    kind: str = "vla"
    size: str = "default"         # tiny | small (= default) | small_p16 | base | base_p16 | deploy (model.SIZES)
    cameras: List[str] = field(default_factory=lambda: ["agentview_rgb", "eye_in_hand_rgb"])
    max_instr_len: int = 24
    proprio: List[str] = field(default_factory=list, metadata=KEYED_IF_SET)   # e.g. [ee_pos, ee_ori, gripper_states]
    label_sigma: float = field(default=0.0, metadata=KEYED_IF_SET)   # BC target: one-hot bin (0) or HL-Gauss of this std in bins

    # token distributions: also the authors' logits distance; SIS may measure each token's expected action
    distances: ClassVar[tuple[str, ...]] = ("l2", "kl", "logits_mse")
    saliency_scores: ClassVar[tuple[str, ...]] = ("action", "mean_action")
    lockstep: ClassVar[bool] = True     # act_batch: batch-1 greedy tokens (a near-tie row decodes alone)

    def check(self, key: str) -> None:
        from .model import SIZES
        require(self.size in SIZES, f"{key}.size", f"got {self.size!r}; one of {', '.join(SIZES)}")
        require(len(self.cameras) >= 1, f"{key}.cameras", "needs at least one camera key")
        require(self.label_sigma >= 0, f"{key}.label_sigma", f"got {self.label_sigma}; a std in bins, >= 0 (0: one-hot)")

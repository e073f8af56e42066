"""``policy=cilrs``: the driving policy's settings (torch-free: the config schema imports it)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, List

from ...errors import require


@dataclass
class CilrsPolicyConfig:
    kind: str = "cilrs"
    blocks: List[int] = field(default_factory=lambda: [2, 2, 2, 2])   # ResNet-18 layout; [3, 4, 6, 3]: ResNet-34
    width: int = 16               # channels of the first stage (torchvision's ResNets: 64)
    hidden: int = 256             # width of the measurement, join and branch MLPs
    speed_scale: float = 30.0     # m/s -> the speed input and target, divided by this
    speed_loss_weight: float = 0.05   # CILRS's speed-prediction term
    dropout: float = 0.0

    distances: ClassVar[tuple[str, ...]] = ("l2", "kl")
    saliency_scores: ClassVar[tuple[str, ...]] = ("action",)
    lockstep: ClassVar[bool] = True     # act_batch (RowExact) is bit-exact: evaluation may batch envs

    def check(self, key: str) -> None:
        require(len(self.blocks) == 4 and min(self.blocks) >= 1, f"{key}.blocks", "four positive block counts")
        require(self.width >= 4 and self.hidden >= 8, key, "width >= 4 and hidden >= 8")

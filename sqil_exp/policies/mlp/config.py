"""``policy=mlp``: the physics policy's settings (torch-free: the config schema imports it)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, List

from ...errors import require


@dataclass
class MlpPolicyConfig:
    kind: str = "mlp"
    hidden: List[int] = field(default_factory=lambda: [256, 256])
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    std: str = "fixed"          # fixed (unit) | learned (one per action dim) | state (predicted per state)
    obs_std_min: float = 1e-3   # floor of the observation normaliser's per-dimension std

    distances: ClassVar[tuple[str, ...]] = ("l2", "kl")          # the D its Gaussian head offers
    saliency_scores: ClassVar[tuple[str, ...]] = ("action",)     # what SIS may measure moving
    lockstep: ClassVar[bool] = True     # act_batch (RowExact) is bit-exact: evaluation may batch envs

    def check(self, key: str) -> None:
        require(self.obs_std_min > 0, f"{key}.obs_std_min", "must be > 0")
        require(self.std in ("fixed", "learned", "state"), f"{key}.std",
                f"got {self.std!r}; fixed | learned | state")
        require(len(self.hidden) >= 1 and min(self.hidden) >= 1, f"{key}.hidden", "needs positive widths")

"""``policy=flow``: the pi0-style flow-matching policy's settings (torch-free: the config schema imports it)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, List

from ...errors import require


@dataclass
class FlowPolicyConfig:
    kind: str = "flow"
    size: str = "default"           # the prefix: the compact VLA's vision encoder and decoder (vla/model.SIZES)
    cameras: List[str] = field(default_factory=lambda: ["agentview_rgb", "eye_in_hand_rgb"])
    max_instr_len: int = 24
    proprio: List[str] = field(default_factory=list)   # one standardised proprioception token in the prefix
    horizon: int = 8                # H: actions per denoised chunk
    execute: int = 1                # actions of each chunk played before the next (1: receding horizon)
    expert_width: int = 128         # the action expert's residual width (its attention uses the prefix's heads)
    integration_steps: int = 10     # Euler steps from noise (t = 1) to the chunk (t = 0)
    time_sampling: str = "beta"     # beta: t ~ Beta(1.5, 1) as pi0 | uniform
    noise_seed: int = 0             # inference starts every chunk from this one draw: the policy is a function

    distances: ClassVar[tuple[str, ...]] = ("l2",)       # D: L2 between the velocity fields at the same (x_t, t)
    saliency_scores: ClassVar[tuple[str, ...]] = ("action",)   # the integrated first action, fixed noise
    lockstep: ClassVar[bool] = False    # continuous actions: a batched call moves them in the last bits

    def check(self, key: str) -> None:
        from ..vla.model import SIZES
        require(self.size in SIZES, f"{key}.size", f"got {self.size!r}; one of {', '.join(SIZES)}")
        require(len(self.cameras) >= 1, f"{key}.cameras", "needs at least one camera key")
        require(self.horizon >= 1, f"{key}.horizon", f"got {self.horizon}; actions per chunk, >= 1")
        require(1 <= self.execute <= self.horizon, f"{key}.execute",
                f"got {self.execute}; actions of a chunk played before replanning, 1..horizon ({self.horizon})")
        require(self.expert_width >= 8, f"{key}.expert_width", f"got {self.expert_width}; >= 8")
        require(self.integration_steps >= 1, f"{key}.integration_steps", "must be >= 1")
        require(self.time_sampling in ("beta", "uniform"), f"{key}.time_sampling",
                f"got {self.time_sampling!r}; beta | uniform")

"""Typed configuration schema.

Every group in ``conf/`` extends one of these dataclasses (its yaml names the schema in its
defaults list), so a misspelt key fails when Hydra composes the config. Range checks live in
``check()`` methods; :func:`to_typed` runs them all right after composition, before any work,
and raises :class:`ConfigError` naming the offending key.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from .cache import KEYED_AS_DEFAULT, KEYED_IF_SET, NOT_KEYED, keyed_if
from .errors import ConfigError, require as _require

__all__ = ["ConfigError", "Config", "compose", "to_typed"]


# ---------------------------------------------------------------- environments
@dataclass
class DmcEnvConfig:
    domain: str = "dmc"
    name: str = MISSING          # short task id used in reports, e.g. cartpole_balance
    dmc_domain: str = MISSING    # dm_control suite domain, e.g. cartpole
    dmc_task: str = MISSING      # dm_control suite task, e.g. balance
    episode_length: int = 1000   # control steps of one episode (DMC default: 1000)
    expert_steps: int = 100_000  # the expert budget this task needs (read by expert/sac.yaml)
    # the expert return the task needs (read by expert/lean_sac.yaml): training stops once it is reached
    expert_target: Optional[float] = field(default=None, metadata=KEYED_IF_SET)
    # the SAC expert's entropy target this task needs (read by expert/lean_sac.yaml); null: -|A|
    expert_target_entropy: Optional[float] = field(default=None, metadata=KEYED_IF_SET)
    # the SAC expert's n-step target this task uses (read by expert/lean_sac.yaml). Not keyed here:
    # expert.n_step carries it into the expert's key, so a task's default keeps the key of the override
    expert_n_step: int = field(default=1, metadata=NOT_KEYED)
    # the SAC expert's stand margin and its decay this task uses (hopper-stand; read by expert/lean_sac.yaml),
    # not keyed here for the same reason: expert.stand_margin and expert.stand_margin_decay key them
    expert_stand_margin: float = field(default=0.0, metadata=NOT_KEYED)
    expert_stand_margin_decay: Optional[List[int]] = field(default=None, metadata=NOT_KEYED)

    def check(self, key: str) -> None:
        _require(self.episode_length >= 1, f"{key}.episode_length", "must be >= 1")


@dataclass
class TownConfig:
    lanes: int = 4
    amplitude: float = 0.0        # lateral amplitude of a winding road, m (0: straight)
    wavelength: float = 400.0     # m


@dataclass
class WeatherConfig:
    grey_weights: List[float] = field(default_factory=lambda: [0.2989, 0.5870, 0.1140])  # RGB -> grey
    contrast: float = 1.0
    brightness: float = 0.0       # grey-level offset
    noise_std: float = 0.0        # grey levels of per-pixel sensor noise


@dataclass
class NavigatorConfig:
    """Time constants of the IDM twin's lateral controller (highway-env's ControlledVehicle:
    heading 0.2 s, lateral 0.6 s, tuned for its 15 Hz simulation; at a 5 Hz policy they overshoot)."""
    tau_heading: float = 0.4      # s
    tau_lateral: float = 1.0      # s
    max_heading: float = field(default=0.7853981633974483, metadata=KEYED_IF_SET)  # rad (pi / 4): cap on the heading reference's offset to the lane


@dataclass
class HighwayEnvConfig:
    domain: str = "highway"
    name: str = "highway"
    vehicles: int = 30
    density: float = 1.5          # highway-env vehicles_density (1 = its default spacing)
    policy_frequency: int = 5     # Hz
    simulation_frequency: int = 10
    route_length: float = 500.0   # m: the fixed route of one episode
    max_steps: int = 150          # policy steps before a route counts as not completed
    target_speed: float = 30.0    # the navigator's (IDM) desired speed, m/s
    image: List[int] = field(default_factory=lambda: [128, 64])   # along x the road, across it
    stack: int = 4
    scaling: float = 1.75         # pixels per metre
    train_town: TownConfig = field(default_factory=TownConfig)
    new_town: TownConfig = field(default_factory=lambda: TownConfig(lanes=3, amplitude=4.0))
    # more layouts of the train town: an episode of a train-town condition (tt, tn) with seed s plays layout
    # (s // len(its weathers)) mod count of [train_town, *train_towns], so with the weathers every pairing
    # recurs; the new town stays one layout none of them is
    train_towns: List[TownConfig] = field(default_factory=list, metadata=KEYED_IF_SET)
    train_weathers: List[WeatherConfig] = field(default_factory=lambda: [WeatherConfig()])
    new_weathers: List[WeatherConfig] = field(default_factory=lambda: [WeatherConfig(contrast=0.6)])
    navigator: NavigatorConfig = field(default_factory=NavigatorConfig)
    conditions: List[str] = field(default_factory=lambda: ["tt", "tn", "nt", "nn"])
    demo_condition: str = "tt"

    def check(self, key: str) -> None:
        for c in list(self.conditions) + [self.demo_condition]:
            _require(len(c) == 2 and not set(c) - {"t", "n"}, f"{key}.conditions",
                     f"got {c!r}; a condition is town+weather from t (train) / n (new): tt, tn, nt, nn")
        _require(len(self.image) == 2 and min(self.image) >= 8, f"{key}.image", "needs [along, across] >= 8 px")
        _require(self.route_length > 0 and self.max_steps >= 1, key, "route_length > 0 and max_steps >= 1")
        for t in ("train_town", "new_town"):
            _require(getattr(self, t).lanes >= 2, f"{key}.{t}.lanes", "a town needs >= 2 lanes")
        for i, t in enumerate(self.train_towns):
            _require(t.lanes >= 2, f"{key}.train_towns[{i}].lanes", "a town needs >= 2 lanes")
            _require(t != self.new_town, f"{key}.train_towns[{i}]", "is the new town's layout; the new town must "
                     "stay one the policy never trained on")
        for w in ("train_weathers", "new_weathers"):
            _require(len(getattr(self, w)) >= 1, f"{key}.{w}", "needs at least one weather")
        _require(min(self.navigator.tau_heading, self.navigator.tau_lateral) > 0, f"{key}.navigator",
                 "time constants must be > 0 s")


LIBERO_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")


@dataclass
class LiberoEnvConfig:
    domain: str = "libero"
    name: str = MISSING             # the suite's name in reports
    suite: str = MISSING            # libero_spatial | libero_object | libero_goal | libero_10
    tasks: List[int] = field(default_factory=lambda: list(range(10)))   # each task is one evaluation condition
    image_size: int = 128
    cameras: List[str] = field(default_factory=lambda: ["agentview", "robot0_eye_in_hand"])
    max_steps: Optional[int] = None  # null: OpenVLA's budget (spatial 220, object 280, goal 300, long 520)
    wait_steps: int = 10             # no-op steps after a reset, as OpenVLA's LIBERO evaluation
    init_states: int = field(default=50, metadata=NOT_KEYED)   # the suite's fixed evaluation states per task
    # at most this many envs a worker steps together (caps eval.lockstep): an env with its render context
    # holds ~0.76 GB (benchmarks/libero_step.py --memory 6)
    lockstep_envs: int = field(default=4, metadata=NOT_KEYED)

    def check(self, key: str) -> None:
        _require(self.suite in LIBERO_SUITES, f"{key}.suite", f"got {self.suite!r}; one of {', '.join(LIBERO_SUITES)}")
        _require(len(self.tasks) >= 1 and min(self.tasks) >= 0, f"{key}.tasks", "needs task ids >= 0")
        _require(len(self.cameras) >= 1, f"{key}.cameras", "needs at least one camera")
        _require(self.lockstep_envs >= 1, f"{key}.lockstep_envs",
                 f"got {self.lockstep_envs}; the envs a worker holds, >= 1")


# ---------------------------------------------------------------- experts
@dataclass
class SacExpertConfig:
    kind: str = "sac"
    total_steps: int = 100_000
    learning_starts: int = 5_000
    batch_size: int = 256
    learning_rate: float = 3e-4
    buffer_size: int = 1_000_000
    train_freq: int = 1
    gradient_steps: int = 1
    net_arch: List[int] = field(default_factory=lambda: [256, 256])
    checkpoint_every: int = 10_000
    eval_episodes: int = 5
    seed: int = 0

    def check(self, key: str) -> None:
        _require(self.total_steps >= 1, f"{key}.total_steps", "must be >= 1")
        _require(self.checkpoint_every >= 1, f"{key}.checkpoint_every", "must be >= 1")
        _require(self.eval_episodes >= 1, f"{key}.eval_episodes", "must be >= 1")


@dataclass
class LeanSacExpertConfig:
    kind: str = "lean_sac"        # SB3's SAC update in plain torch (sqil_exp/domains/lean_sac.py)
    total_steps: int = 100_000    # env steps; the replay buffer keeps every transition
    learning_starts: int = 5_000  # uniform random actions first
    batch_size: int = 256
    learning_rate: float = 3e-4
    train_freq: int = 1           # env steps between rounds of updates
    gradient_steps: int = 1       # updates per round
    net_arch: List[int] = field(default_factory=lambda: [256, 256])
    # env steps between saved states (at an episode's end); not keyed: a resumed run is the uninterrupted one
    checkpoint_every: int = field(default=25_000, metadata=NOT_KEYED)
    eval_episodes: int = 5
    seed: int = 0
    # stop before total_steps once the greedy return at a saved state (eval_episodes episodes of their own
    # seeds, logged in curve.csv with every saved state) reaches this; null: train to total_steps
    target_return: Optional[float] = field(default=None, metadata=KEYED_IF_SET)
    # the policy entropy the temperature steers to (nats per action); null: -|A| (SB3's). Higher keeps a
    # task with a sparse reward exploring longer (hopper-stand pays only once the torso is above 0.6 m)
    target_entropy: Optional[float] = field(default=None, metadata=KEYED_IF_SET)
    # rewards the critics' target sums before it bootstraps (within the episode); 1: SB3's one-step target
    n_step: int = field(default=1, metadata=KEYED_IF_SET)
    # hopper-stand only: the reward the critics learn from pays the stand term below 0.6 m too, a Gaussian
    # tolerance with this margin (m), as walker-stand's own reward does; 0: the task's reward (0 until the
    # torso is above 0.6 m). The curve, the record and every evaluation keep the task's reward.
    stand_margin: float = field(default=0.0, metadata=KEYED_IF_SET)
    # [start, end] env steps: the margin falls linearly from stand_margin at start to 0 (the task's reward) at
    # end, in blocks of 1000 steps, and every stored transition's reward is recomputed at each block's margin
    # (a curriculum: rising pays first, then only standing does); null: the margin stays
    stand_margin_decay: Optional[List[int]] = field(default=None, metadata=KEYED_IF_SET)

    def check(self, key: str) -> None:
        _require(self.total_steps >= 1, f"{key}.total_steps", "must be >= 1")
        _require(self.n_step >= 1, f"{key}.n_step", "must be >= 1 (1: the one-step target)")
        _require(0 <= self.stand_margin <= 0.6, f"{key}.stand_margin",
                 f"got {self.stand_margin}; metres below the 0.6 m stand height, 0-0.6 (0: the task's reward)")
        decay = self.stand_margin_decay
        _require(decay is None or (len(decay) == 2 and 0 <= decay[0] < decay[1] and self.stand_margin > 0),
                 f"{key}.stand_margin_decay", f"got {decay}; [start, end] env steps with 0 <= start < end, "
                 f"and a stand_margin > 0 to decay (got {self.stand_margin}), e.g. [150000,350000]")
        _require(self.checkpoint_every >= 1, f"{key}.checkpoint_every", "must be >= 1")
        _require(self.batch_size >= 1, f"{key}.batch_size", "must be >= 1")
        _require(self.train_freq >= 1 and self.gradient_steps >= 0, f"{key}.train_freq",
                 "train_freq must be >= 1 and gradient_steps >= 0")


@dataclass
class IdmExpertConfig:
    kind: str = "idm"             # highway-env's IDM + MOBIL twin of the ego (no training)
    eval_episodes: int = 10       # the expert's own record, reported beside the table
    # the conditions its record is measured in beside the demo condition (e.g. [nt]: can the navigator
    # itself drive the new town?), each reported beside the policies' row
    conditions: List[str] = field(default_factory=list, metadata=KEYED_IF_SET)

    def check(self, key: str) -> None:
        _require(self.eval_episodes >= 1, f"{key}.eval_episodes", "must be >= 1")
        for c in self.conditions:
            _require(len(c) == 2 and not set(c) - {"t", "n"}, f"{key}.conditions",
                     f"got {c!r}; a condition is town+weather from t (train) / n (new): tt, tn, nt, nn")


@dataclass
class ScriptedExpertConfig:
    kind: str = "scripted"        # LIBERO: a scripted expert on privileged simulator state
    eval_episodes: int = 2        # per task, the expert's own record (without cameras)

    def check(self, key: str) -> None:
        _require(self.eval_episodes >= 1, f"{key}.eval_episodes", "must be >= 1")


# ---------------------------------------------------------------- demonstrations
@dataclass
class DemosConfig:
    episodes: int = 10           # N expert episodes recorded (per task where a suite has tasks)
    seed: int = 1000             # env seeds seed, seed+1, ...: disjoint from evaluation seeds
    path: Optional[str] = None   # an existing HDF5 file (or a folder of LIBERO task files) instead of recording
    max_attempts: int = field(default=3, metadata=KEYED_IF_SET)   # x episodes: expert tries for successful demos
    workers: int = field(default=2, metadata=NOT_KEYED)           # parallel recording processes
    # noise injection (DART / CIL): the executed action is the expert's plus Ornstein-Uhlenbeck noise of this
    # std per action dimension, the recorded one the expert's own, so the demos show recoveries from drift
    action_noise: List[float] = field(default_factory=list, metadata=KEYED_IF_SET)
    noise_correlation: float = field(default=0.8, metadata=KEYED_IF_SET)   # OU: x' = c x + sqrt(1 - c^2) sigma e

    def noise(self) -> str:
        """How a report names the demos' noise injection (a table's ``demo_noise`` pivot)."""
        if not any(self.action_noise):
            return "noise-free"
        return f"noise {'/'.join(f'{x:g}' for x in self.action_noise)}"

    def check(self, key: str) -> None:
        _require(self.episodes >= 1, f"{key}.episodes", f"got {self.episodes}; must be >= 1 (N, the number of demo episodes)")
        _require(all(x >= 0 for x in self.action_noise) and 0 <= self.noise_correlation < 1, key,
                 "action_noise stds >= 0 and noise_correlation in [0, 1)")


# ---------------------------------------------------------------- policies: sqil_exp/policies/<kind>/config.py
# ---------------------------------------------------------------- quantizer
@dataclass
class QuantizerConfig:
    """The fields every quantizer's config shares; one subclass per algorithm (``RtnLsqConfig``, ``AwqConfig``,
    ``QuaRotConfig``), ``name`` the handler in ``sqil_exp/quant/<name>.py``. Every field here enters the
    quantize stage key as it always did; a subclass's own fields are keyed only when set (KEYED_IF_SET)."""
    name: str = "rtn_lsq"          # the registered quantizer (sqil_exp.quant.registry)
    weight_bits: int = 4
    act_bits: Optional[int] = 4    # null: weight-only
    granularity: str = "tensor"    # tensor | channel
    act_range: str = "max"         # calibration range of activations: max | percentile | mse
    act_percentile: float = 99.99
    # the weights' range (rtn_lsq): max | mse (the step of least round-trip error; act_range=mse likewise)
    weight_range: str = field(default="max", metadata=KEYED_IF_SET)
    calib_samples: int = 2048
    quantize_first: bool = True
    quantize_last: bool = True
    # the first layer's weight and input bits (rtn_lsq; null: weight_bits / act_bits like every other layer)
    first_bits: Optional[int] = field(default=None, metadata=KEYED_IF_SET)
    step_init: str = "ptq"         # LSQ steps start from the PTQ scales (ptq) or LSQ's 2 mean|x|/sqrt(Qp)
    learn_steps: bool = True
    # weight-only PTQ of the VLA (AwqConfig, QuaRotConfig) and its QLoRA fine-tuning
    group_size: int = field(default=128, metadata=KEYED_IF_SET)      # weights per scale; -1: one per output channel
    parts: str = field(default="decoder", metadata=KEYED_IF_SET)     # decoder | vision | both
    clip_search: bool = field(default=False, metadata=KEYED_IF_SET)  # AWQ's clipping search
    alpha_grid: int = field(default=20, metadata=KEYED_IF_SET)       # AWQ's scale-search grid
    rotation_seed: int = field(default=0, metadata=KEYED_IF_SET)     # QuaRot's random Hadamard signs
    lora_rank: int = field(default=32, metadata=KEYED_IF_SET)        # QLoRA adapters on the frozen base
    lora_alpha: float = field(default=16.0, metadata=KEYED_IF_SET)

    def setting(self) -> str:
        """How a report names this quantizer's setting (a table's ``setting`` pivot): its name, and where a
        weight-only quantizer picks them, the parts and the group size (bits are their own pivot)."""
        return self.name

    def check(self, key: str) -> None:
        from .quant.registry import handler   # noqa: PLC0415

        try:
            handler(self.name)
        except KeyError as e:
            raise ConfigError(f"{key}.name: got {self.name!r}; {e.args[0]}") from None
        _require(self.first_bits is None or (self.quantize_first and self.first_bits >= 2), f"{key}.first_bits",
                 f"got {self.first_bits}; the first layer's bits (>= 2) need quantizer.quantize_first=true "
                 "(false keeps that layer at full precision)")
        own = type(self).__dataclass_fields__["name"].default
        _require(self.name == own, f"{key}.name",
                 f"got {self.name!r} on the {type(self).__name__} schema, which is {own!r}'s "
                 f"(name /schema/quantizer/{self.name}@_here_ in the option's defaults list)")
        _require(2 <= self.weight_bits <= 16, f"{key}.weight_bits",
                 f"got {self.weight_bits}; bits must lie in 2..16 (the paper studies 3, 4, 8)")
        if self.act_bits is not None:
            _require(2 <= self.act_bits <= 16, f"{key}.act_bits",
                     f"got {self.act_bits}; bits must lie in 2..16, or null for weight-only")
        _require(self.calib_samples >= 1, f"{key}.calib_samples", "must be >= 1")


@dataclass
class IdentityConfig(QuantizerConfig):
    """No quantization: the PTQ stage passes the FP policy through and the fine-tunes train its FP weights
    (``quantizer=none``). The control that tells what fine-tuning itself does (a fresh optimiser, the
    method's objective and budget) from what quantization does."""
    name: str = "identity"
    weight_bits: int = 32
    act_bits: Optional[int] = None

    def check(self, key: str) -> None:
        _require(self.name == "identity", f"{key}.name", f"got {self.name!r} on the identity schema")
        _require(self.weight_bits == 32 and self.act_bits is None, f"{key}.weight_bits",
                 f"got weight_bits={self.weight_bits}, act_bits={self.act_bits}; quantizer=none keeps FP32 "
                 "(32, null); pick another quantizer to quantize")


@dataclass
class RtnLsqConfig(QuantizerConfig):
    """RTN PTQ of weights and activations (MLP/CNN), LSQ fake quantization for fine-tuning."""
    name: str = "rtn_lsq"

    def check(self, key: str) -> None:
        super().check(key)
        _require(self.granularity in ("tensor", "channel"), f"{key}.granularity", "tensor | channel")
        _require(self.act_range in ("max", "percentile", "mse"), f"{key}.act_range", "max | percentile | mse")
        _require(self.weight_range in ("max", "mse"), f"{key}.weight_range", "max | mse")
        _require(0 < self.act_percentile <= 100, f"{key}.act_percentile", "must lie in (0, 100]")
        _require(self.step_init in ("ptq", "lsq"), f"{key}.step_init", "ptq | lsq")


@dataclass
class _WeightOnlyConfig(QuantizerConfig):
    """Weight-only group-wise PTQ of the policy's ``quant_spec`` linears; QLoRA fine-tuning."""

    def setting(self) -> str:
        return f"{self.name} {self.parts} {'per-channel' if self.group_size == -1 else f'g{self.group_size}'}"

    def check(self, key: str) -> None:
        super().check(key)
        _require(self.parts in ("decoder", "vision", "both"), f"{key}.parts", "decoder | vision | both")
        _require(self.group_size == -1 or self.group_size >= 8, f"{key}.group_size", "-1 (per channel) or >= 8")
        _require(self.lora_rank >= 1, f"{key}.lora_rank", f"got {self.lora_rank}; must be >= 1")


@dataclass
class RtnGroupConfig(_WeightOnlyConfig):
    """Round-to-nearest, weight-only, group-wise: no search (``alpha_grid`` and ``clip_search`` are unused)."""
    name: str = "rtn_group"


@dataclass
class AwqConfig(_WeightOnlyConfig):
    """AWQ: activation-aware scales (``alpha_grid``), optional clipping search (``clip_search``)."""
    name: str = "awq"

    def check(self, key: str) -> None:
        super().check(key)
        _require(self.alpha_grid >= 2, f"{key}.alpha_grid", f"got {self.alpha_grid}; must be >= 2")


@dataclass
class QuaRotConfig(_WeightOnlyConfig):
    """QuaRot: the rotated residual stream (``rotation_seed``), then ``rounding``: rtn, or gptq on the first
    ``gptq_samples`` calibration states (null: all ``calib_samples``) with damping ``gptq_damp``."""
    name: str = "quarot"
    rounding: str = field(default="rtn", metadata=KEYED_IF_SET)              # rtn | gptq
    gptq_samples: Optional[int] = field(default=None, metadata=KEYED_IF_SET)
    gptq_damp: float = field(default=0.01, metadata=KEYED_IF_SET)             # x mean diag(H), added to H

    def check(self, key: str) -> None:
        super().check(key)
        _require(self.rounding in ("rtn", "gptq"), f"{key}.rounding", f"got {self.rounding!r}; rtn | gptq")
        _require(self.gptq_samples is None or self.gptq_samples >= 1, f"{key}.gptq_samples",
                 f"got {self.gptq_samples}; >= 1, or null for all calib_samples")
        _require(self.gptq_damp > 0, f"{key}.gptq_damp", f"got {self.gptq_damp}; must be > 0")


# ---------------------------------------------------------------- method (objective)
METHODS = ("fp", "ptq", "qat", "qrd", "sqil", "lppd", "sqil_visits")   # the files of conf/method/


@dataclass
class MethodConfig:
    """The fine-tune's objective; its key is this config (``objective``): every field but the label and the
    stage switches, beta and p only under the ``sis`` weighting that reads them. A new field enters the key."""
    name: str = field(default=MISSING, metadata=NOT_KEYED)   # fp | ptq | qat | qrd | sqil | lppd | sqil_visits
    quantized: bool = field(default=True, metadata=NOT_KEYED)   # evaluate a quantized policy
    finetune: bool = field(default=True, metadata=NOT_KEYED)    # fine-tune the quantized policy (else: PTQ as is)
    bc_weight: float = 1.0         # weight of the BC / QAT term (Eq. 1 / Eq. 3)
    distill_weight: float = 1.0    # weight of the distillation term (Eq. 6)
    weighting: str = "sis"         # distillation weights: sis (beta on the top-p) | uniform | raw_sis (SIS / mean SIS)
    beta: float = field(default=2.0, metadata=keyed_if(lambda m: m.weighting == "sis"))
    p: float = field(default=0.2, metadata=keyed_if(lambda m: m.weighting == "sis"))
    distance: str = "l2"           # D: l2 | kl | logits_mse (token policies: the authors' code's QRD)
    # the distillation term also on the states the student visits: R rounds of visit_episodes episodes each,
    # labelled by FP (sqil_exp/visits.py; 0: the demo states only, the paper's objective)
    visit_rounds: int = field(default=0, metadata=KEYED_IF_SET)
    visit_episodes: int = field(default=10, metadata=keyed_if(lambda m: m.visit_rounds > 0))

    def check(self, key: str) -> None:
        _require(self.visit_rounds >= 0, f"{key}.visit_rounds", f"got {self.visit_rounds}; rounds, >= 0 (0: none)")
        _require(1 <= self.visit_episodes <= 10_000, f"{key}.visit_episodes",
                 f"got {self.visit_episodes}; episodes a round, 1-10000 (each round's env seeds are 10000 apart)")
        if self.visit_rounds:
            _require(self.finetune and self.distill_weight > 0, f"{key}.visit_rounds",
                     "visited states carry the distillation term only (no expert action there): it needs a "
                     "fine-tune with distill_weight > 0 (method=sqil, qrd or lppd)")
        _require(self.name in METHODS, f"{key}.name",
                 f"unknown method {self.name!r}; choose one of {', '.join(METHODS)} (conf/method/)")
        _require(self.beta >= 1.0, f"{key}.beta",
                 f"got {self.beta}; beta must be >= 1 (it up-weights the salient states)")
        _require(0.0 < self.p < 1.0, f"{key}.p", f"got {self.p}; p is the salient fraction, in (0, 1)")
        _require(self.distance in ("l2", "kl", "logits_mse"), f"{key}.distance",
                 f"got {self.distance!r}; D is l2, kl or logits_mse (token policies)")
        _require(self.weighting in ("sis", "uniform", "raw_sis"), f"{key}.weighting",
                 f"got {self.weighting!r}; sis | uniform | raw_sis")
        _require(self.bc_weight >= 0 and self.distill_weight >= 0, key, "loss weights must be >= 0")
        if self.finetune:
            _require(self.quantized, f"{key}.finetune", "fine-tuning needs quantized: true")
            _require(self.bc_weight + self.distill_weight > 0, key, "a fine-tune needs a nonzero loss weight")


# ---------------------------------------------------------------- saliency
@dataclass
class SaliencyConfig:
    perturbation: str = "gaussian"  # state vectors: gaussian | laplacian | uniform noise on one dimension
    noise_scale: float = 1.0        # noise std in units of that dimension's (or the pixels') std over the demos
    blur_sigma: float = 3.0         # px: the Gaussian blur that replaces a patch (perturbation: blur)
    samples: int = 1                # noise draws per position, averaged
    every_k: int = 4                # k: score every k-th frame, the frames between reuse the score
    grid: int = 8                   # N: N x N patches for image observations
    batch_states: int = 256
    seed: int = 0
    # what moves: the policy's action (act) or, for a token policy, each token's expected action (mean_action)
    score: str = field(default="action", metadata=KEYED_IF_SET)

    def check(self, key: str) -> None:
        _require(self.every_k >= 1, f"{key}.every_k", f"got {self.every_k}; k must be >= 1")
        _require(self.score in ("action", "mean_action"), f"{key}.score",
                 f"got {self.score!r}; action | mean_action (token policies)")
        _require(self.grid >= 1, f"{key}.grid", f"got {self.grid}; N must be >= 1")
        _require(self.samples >= 1, f"{key}.samples", "must be >= 1")
        _require(self.noise_scale > 0, f"{key}.noise_scale", "must be > 0")
        _require(self.perturbation in ("gaussian", "laplacian", "uniform", "blur", "mean", "noise"),
                 f"{key}.perturbation", "gaussian | laplacian | uniform (vectors); blur | mean | noise (images)")


# ---------------------------------------------------------------- training
@dataclass
class StageTrainConfig:
    steps: int = 20_000
    lr: float = 3e-4
    batch_size: int = 256
    weight_decay: float = 0.0
    augment_shift: int = field(default=0, metadata=KEYED_IF_SET)   # DrQ random shift of images, pixels (0: none)
    # a random contrast, brightness and noise for each image, of this strength (0: none; 1: obs.PHOTOMETRIC)
    augment_photometric: float = field(default=0.0, metadata=KEYED_IF_SET)
    lr_schedule: str = field(default="constant", metadata=KEYED_IF_SET)   # constant | cosine (to 0 at `steps`)
    warmup_steps: int = field(default=0, metadata=KEYED_IF_SET)           # linear warm-up from lr / warmup_steps
    ema_decay: float = field(default=0.0, metadata=KEYED_IF_SET)          # > 0: the stage's policy is this EMA of the weights
    # the quantizers' learned step sizes (LSQ) in their own Adam group at this rate (null: the stage's lr);
    # Adam's per-parameter scaling cancels LSQ's gradient scale g, so a separate rate is how to slow them
    step_lr: Optional[float] = field(default=None, metadata=KEYED_IF_SET)

    def check(self, key: str) -> None:
        _require(self.steps >= 1, f"{key}.steps", "must be >= 1")
        _require(self.lr_schedule in ("constant", "cosine"), f"{key}.lr_schedule",
                 f"got {self.lr_schedule!r}; use constant or cosine")
        _require(self.warmup_steps >= 0, f"{key}.warmup_steps", f"got {self.warmup_steps}; must be >= 0")
        _require(0 <= self.ema_decay < 1, f"{key}.ema_decay", f"got {self.ema_decay}; in [0, 1) (0: no weight average)")
        _require(self.augment_shift >= 0, f"{key}.augment_shift", "must be >= 0 (pixels; 0 turns it off)")
        _require(0 <= self.augment_photometric <= 2, f"{key}.augment_photometric",
                 f"got {self.augment_photometric}; a strength in [0, 2] (0 turns it off; 1: obs.PHOTOMETRIC's ranges)")
        _require(self.lr > 0, f"{key}.lr", "must be > 0")
        _require(self.step_lr is None or self.step_lr > 0, f"{key}.step_lr",
                 f"got {self.step_lr}; the quantizer steps' learning rate, > 0 (null: the stage's lr)")
        _require(self.batch_size >= 1, f"{key}.batch_size", "must be >= 1")


@dataclass
class TrainerConfig:
    fp: StageTrainConfig = field(default_factory=StageTrainConfig)
    finetune: StageTrainConfig = field(default_factory=StageTrainConfig)
    accelerator: str = "cpu"
    devices: Any = 1
    strategy: str = "auto"
    precision: str = "32-true"
    threads: int = 1                # torch intra-op threads per run (runs themselves go in parallel)
    checkpoint_every: int = 2_000
    log_every: int = 100
    progress_bar: bool = True

    def check(self, key: str) -> None:
        self.fp.check(f"{key}.fp")
        self.finetune.check(f"{key}.finetune")
        _require(self.threads >= 1, f"{key}.threads", "must be >= 1")
        _require(self.checkpoint_every >= 1, f"{key}.checkpoint_every", "must be >= 1")


# ---------------------------------------------------------------- evaluation
@dataclass
class EvalConfig:
    episodes: int = 10              # E episodes per evaluation seed
    seeds: int = 1                  # S evaluation seeds
    seed: int = 100_000             # first env seed; FP and quantized policies see the same ones
    # parallel evaluation processes: the same episodes for any count (each keeps its env seed, and a batched
    # call is each row's batch-1 call), so the key holds the default, 2, whatever it is
    workers: int = field(default=2, metadata=KEYED_AS_DEFAULT)
    episode_timeout: float = 600.0  # seconds; a hung episode counts as failed
    references: bool = True         # also evaluate the FP (and PTQ) policy this run starts from
    brightness: float = field(default=1.0, metadata=KEYED_IF_SET)   # images at 100 / 80 / 60 % (LIBERO)
    paraphrase: Optional[str] = field(default=None, metadata=KEYED_IF_SET)  # "pick up" -> grab | remove | lift
    videos: int = field(default=0, metadata=NOT_KEYED)   # episodes per condition saved as mp4 (+ eval_info.json)
    # envs a worker steps together, one batched policy call a step (MLP and CILRS; others play one):
    # the same episodes as one at a time, bit for bit, so not part of the key
    lockstep: int = field(default=16, metadata=NOT_KEYED)
    # a table evaluated in rounds (sqil_exp.sweep): round_episodes more episodes per condition and seed a
    # round until every target pair's 95 % CI half-width is <= target_halfwidth (the metric's units, e.g.
    # points), or max_episodes; the rule reads widths only, never signs. One evaluation's result is its
    # episode count's, so none of them is part of the key.
    target_halfwidth: Optional[float] = field(default=None, metadata=NOT_KEYED)
    max_episodes: Optional[int] = field(default=None, metadata=NOT_KEYED)
    round_episodes: int = field(default=1, metadata=NOT_KEYED)
    # a sharded evaluation (e.g. one SLURM job a shard): shard i of K plays the episodes at positions
    # p % K == i of the episode list into its own stage; the unsharded stage (K = 1) takes the finished
    # shards' records and plays only what is missing (sqil_exp.evaluate.merge_shards)
    shards: int = field(default=1, metadata=KEYED_IF_SET)
    shard: int = field(default=0, metadata=KEYED_IF_SET)
    # the first episode index (LIBERO: initial state; elsewhere: env seed offset): 0 for the reports,
    # eval=libero_validation's 40 for choosing settings on episodes no report shows
    first_episode: int = field(default=0, metadata=KEYED_IF_SET)

    def check(self, key: str) -> None:
        _require(self.episodes >= 1, f"{key}.episodes", f"got {self.episodes}; must be >= 1")
        _require(self.seeds >= 1, f"{key}.seeds", f"got {self.seeds}; must be >= 1")
        _require(self.workers >= 1, f"{key}.workers", f"got {self.workers}; must be >= 1")
        _require(self.episode_timeout > 0, f"{key}.episode_timeout",
                 f"got {self.episode_timeout}; seconds before a hung episode counts as failed, > 0")
        _require(0 < self.brightness <= 2, f"{key}.brightness", f"got {self.brightness}; a factor in (0, 2]")
        _require(self.paraphrase in (None, "pick up", "grab", "remove", "lift"), f"{key}.paraphrase",
                 f"got {self.paraphrase!r}; null, 'pick up', grab, remove or lift")
        _require(self.videos >= 0, f"{key}.videos", "must be >= 0")
        _require(self.first_episode >= 0, f"{key}.first_episode", f"got {self.first_episode}; must be >= 0")
        _require(self.lockstep >= 1, f"{key}.lockstep", f"got {self.lockstep}; envs a worker steps together, >= 1")
        _require(self.target_halfwidth is None or self.target_halfwidth > 0, f"{key}.target_halfwidth",
                 f"got {self.target_halfwidth}; a CI half-width in the metric's units, > 0 (null: a fixed count)")
        _require(self.max_episodes is None or self.max_episodes >= self.episodes, f"{key}.max_episodes",
                 f"got {self.max_episodes}; the cap of a table evaluated in rounds, >= eval.episodes ({self.episodes})")
        _require(self.round_episodes >= 1, f"{key}.round_episodes", f"got {self.round_episodes}; must be >= 1")
        _require(self.shards >= 1, f"{key}.shards", f"got {self.shards}; the number of shards, >= 1")
        _require(0 <= self.shard < self.shards, f"{key}.shard",
                 f"got {self.shard}; the shard this job plays, 0 <= eval.shard < eval.shards ({self.shards})")


# ---------------------------------------------------------------- top level
@dataclass
class Config:
    env: Any = MISSING
    expert: Any = MISSING
    demos: DemosConfig = field(default_factory=DemosConfig)
    policy: Any = MISSING
    quantizer: QuantizerConfig = field(default_factory=QuantizerConfig)
    method: MethodConfig = field(default_factory=MethodConfig)
    saliency: SaliencyConfig = field(default_factory=SaliencyConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    seed: int = 0
    cache_dir: str = ".cache"
    stop_after: Optional[str] = None   # expert | demos | fp | saliency | quantize | finetune | evaluate
    tag: str = ""                      # free text carried into metrics (e.g. the sweep name)


STAGES = ("expert", "demos", "fp", "saliency", "quantize", "finetune", "evaluate")

_SCHEMAS = {
    ("env", "dmc_schema"): DmcEnvConfig,
    ("env", "highway_schema"): HighwayEnvConfig,
    ("env", "libero_schema"): LiberoEnvConfig,
    ("expert", "scripted_schema"): ScriptedExpertConfig,
    ("expert", "idm_schema"): IdmExpertConfig,
    ("expert", "sac_schema"): SacExpertConfig,
    ("expert", "lean_sac_schema"): LeanSacExpertConfig,
    ("demos", "schema"): DemosConfig,
    ("quantizer", "schema"): QuantizerConfig,
    ("quantizer", "rtn_lsq_schema"): RtnLsqConfig,
    ("quantizer", "identity_schema"): IdentityConfig,
    ("quantizer", "awq_schema"): AwqConfig,
    ("quantizer", "rtn_group_schema"): RtnGroupConfig,
    ("quantizer", "quarot_schema"): QuaRotConfig,
    ("method", "schema"): MethodConfig,
    ("saliency", "schema"): SaliencyConfig,
    ("trainer", "schema"): TrainerConfig,
    ("eval", "schema"): EvalConfig,
}


def _policy_schemas() -> dict[tuple[str, str], type]:
    """Each policy package's settings class (the dataclass of ``sqil_exp/policies/<kind>/config.py`` whose
    ``kind`` is its package's name): a new policy package needs no line here."""
    import importlib

    from .policies import known_kinds

    out = {}
    for kind in known_kinds():
        module = importlib.import_module(f"sqil_exp.policies.{kind}.config")
        found = [obj for obj in vars(module).values()
                 if isinstance(obj, type) and is_dataclass(obj) and getattr(obj, "kind", None) == kind]
        if len(found) != 1:
            raise ConfigError(f"sqil_exp/policies/{kind}/config.py: needs one settings dataclass with "
                              f"kind = {kind!r}, found {len(found)}")
        out[("policy", kind)] = found[0]
    return out


def policy_settings(kind: str) -> type:
    """The settings dataclass of ``policy.kind=<kind>`` (its ClassVars say what the policy offers)."""
    return _policy_schemas()[("policy", kind)]


def register() -> None:
    """Register the schemas with Hydra's ConfigStore, and the ``pid`` resolver that makes a run folder's
    name unique among the runs going at once (idempotent)."""
    import os

    if not OmegaConf.has_resolver("pid"):
        OmegaConf.register_new_resolver("pid", os.getpid, use_cache=True)
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    for (group, name), node in {**_SCHEMAS, **_policy_schemas()}.items():
        cs.store(group=f"schema/{group}", name=name.removesuffix("_schema"), node=node)


CONF_DIR = Path(__file__).resolve().parents[1] / "conf"


def compose(overrides: list[str] | None = None, hydra_node: bool = False, conf_dir: str | Path | None = None) -> DictConfig:
    """``conf/config.yaml`` (or that of ``conf_dir``, e.g. a sweep's snapshot) with ``overrides``, outside a
    Hydra app (scripts, tests); ``hydra_node`` keeps the ``hydra`` node (mode, sweeper, callbacks)."""
    from hydra import compose as hydra_compose, initialize_config_dir

    register()
    overrides = [o[1:] if o.startswith("+experiment=") else o for o in overrides or []]   # the experiment slot
    with initialize_config_dir(config_dir=str(Path(conf_dir or CONF_DIR).resolve()), version_base="1.3"):
        return hydra_compose("config", overrides=overrides, return_hydra_config=hydra_node)


def to_typed(cfg: DictConfig) -> Config:
    """Turn a composed config into dataclasses and run every range check."""
    try:
        obj = OmegaConf.to_object(cfg)
    except Exception as e:  # missing mandatory values and type errors carry the key in the message
        msg, key = str(e).splitlines()[0], getattr(e, "full_key", None)
        if "Interpolation key" in msg and key:   # e.g. the sac expert's budget ${env.expert_steps} on a driving env
            msg = (f"{key}: {msg}; the chosen group options do not fit together (e.g. the expert of another "
                   "domain: the experiments in conf/experiment/ pick matching ones)")
        raise ConfigError(msg) from e
    if not isinstance(obj, Config):
        raise ConfigError("config was not composed on the base_config schema (conf/config.yaml defaults)")
    for f in fields(obj):
        value = getattr(obj, f.name)
        if is_dataclass(value) and hasattr(value, "check"):
            value.check(f.name)
        elif f.name in ("env", "expert", "policy"):
            raise ConfigError(f"{f.name}: the group option does not name a schema "
                              f"(add e.g. '- {f.name}_schema' is missing in its defaults list)")
    if obj.stop_after is not None:
        _require(obj.stop_after in STAGES, "stop_after", f"got {obj.stop_after!r}; one of {', '.join(STAGES)}")
    offers = type(obj.policy)
    _require(obj.saliency.score in offers.saliency_scores, "saliency.score",
             f"got {obj.saliency.score!r}; policy={obj.policy.kind} offers {', '.join(offers.saliency_scores)}"
             + (" (mean_action needs a token policy, e.g. policy=vla)" if obj.saliency.score == "mean_action" else ""))
    _require(obj.method.distance in offers.distances, "method.distance",
             f"got {obj.method.distance!r}; policy={obj.policy.kind} offers {', '.join(offers.distances)}"
             + (" (logits_mse needs a token policy, e.g. policy=vla)" if obj.method.distance == "logits_mse" else ""))
    _require(not obj.method.visit_rounds or obj.env.domain == "dmc", "method.visit_rounds",
             f"visited states are recorded on state-vector envs of one condition (env.domain=dmc), "
             f"not env.domain={obj.env.domain}")
    margin = getattr(obj.expert, "stand_margin", 0.0)
    _require(not margin or (getattr(obj.env, "dmc_domain", None), getattr(obj.env, "dmc_task", None)) == ("hopper", "stand"),
             "expert.stand_margin", f"a margin of hopper-stand's stand term; env={obj.env.name} has none (leave it 0)")
    from .domains import check

    check(obj)   # the domain's own cross-checks (LIBERO: no more episodes than fixed initial states)
    return obj

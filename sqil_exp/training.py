"""One LightningModule for every objective, and the stage bodies that train with it.

loss = bc_weight * mean_t[-log pi(a_t|s_t)] + distill_weight * mean_t[alpha_t D(pi(s_t), pi_FP(s_t))]

FP (Eq. 1): bc only, full precision. QAT (Eq. 3): bc only, quantized. QRD (Eq. 6): distillation
only, SIS weights. SQIL (Eq. 7): both. LPPD: distillation only, uniform weights.
"""
from __future__ import annotations

import copy
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import lightning as L
import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, Sampler

from .cache import CHECKPOINT
from .demos import load_demos
from .obs import batched_act, length, photometric, random_shift, take, to_tensor


def forward(policy: nn.Module, obs, action: torch.Tensor) -> torch.Tensor:
    """The policy's distribution parameters; a token policy (the VLA) is teacher-forced on the demo action."""
    return policy(obs, action) if getattr(policy, "teacher_forced", False) else policy(obs)


@dataclass(frozen=True)
class Objective:
    bc_weight: float = 1.0
    distill_weight: float = 0.0
    distance: str = "l2"


def lr_factor(schedule: str, warmup: int, total: int) -> Callable[[int], float]:
    """The learning rate's multiplier at optimizer step ``step``: a linear warm-up over the first ``warmup``
    steps, then 1 (``constant``) or a cosine from 1 down to 0 at step ``total`` (``cosine``)."""
    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        if schedule == "constant":
            return 1.0
        t = min((step - warmup) / max(total - warmup, 1), 1.0)
        return 0.5 * (1.0 + math.cos(math.pi * t))
    return factor


class ImitationModule(L.LightningModule):
    """One module for every method: the objective (BC, distillation toward the teacher, or both) is what
    varies. ``schedule`` = (lr_schedule, warmup_steps, total steps), see :func:`lr_factor`.

    ``ema_decay`` > 0 keeps an exponential moving average of the student's weights (``self.ema``, in
    every checkpoint), updated after each optimizer step with decay min(ema_decay, (1 + t) / (10 + t)) at
    the t-th update; :meth:`trained` is then the average rather than the last iterate. The average never feeds
    back into training: the student's trajectory is the one the same run without it takes.
    """

    def __init__(self, student: nn.Module, objective: Objective, lr: float, weight_decay: float = 0.0,
                 teacher: nn.Module | None = None, schedule: tuple[str, int, int] = ("constant", 0, 0),
                 ema_decay: float = 0.0, step_lr: float | None = None):
        super().__init__()
        if objective.distill_weight > 0 and teacher is None:
            raise ValueError("a distillation objective needs the FP teacher")
        self.student, self.objective, self.lr, self.weight_decay = student, objective, lr, weight_decay
        self.schedule, self.ema_decay, self.step_lr = schedule, float(ema_decay), step_lr
        self._floors: list | None = None
        # updates the floor changed; not persistent, so checkpoints of runs before it still resume
        self.register_buffer("floored", torch.zeros((), dtype=torch.long), persistent=False)
        self.teacher = teacher.eval().requires_grad_(False) if teacher is not None else None
        self.ema = copy.deepcopy(student).eval().requires_grad_(False) if self.ema_decay > 0 else None
        if self.ema is not None:
            self.register_buffer("ema_updates", torch.zeros((), dtype=torch.long))

    def loss(self, obs: torch.Tensor, action: torch.Tensor, weight: torch.Tensor,
             demo: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """The batch's terms; ``demo`` (1 for a demo state, 0 for a visited one, see :mod:`visits`) limits BC
        to the states that have an expert action: its mean is over those."""
        out = forward(self.student, obs, action)
        head = self.student.head

        def bc_mean(per_state: torch.Tensor) -> torch.Tensor:
            return per_state.mean() if demo is None else (demo * per_state).sum() / demo.sum().clamp_min(1.0)

        terms: dict[str, torch.Tensor] = {}
        loss = torch.zeros((), device=action.device)
        if self.objective.bc_weight > 0:
            terms["bc"] = bc_mean(head.nll(out, action))
            loss = loss + self.objective.bc_weight * terms["bc"]
            aux = self.student.aux_loss(out)   # e.g. CILRS's speed prediction, part of its imitation loss
            if aux is not None:
                terms["aux"] = bc_mean(aux)
                loss = loss + self.objective.bc_weight * terms["aux"]
        if self.objective.distill_weight > 0:
            with torch.no_grad():
                target = self.teacher.distill_target(obs, action, out)
            terms["distill"] = (weight * head.distance(out, target, self.objective.distance)).mean()
            loss = loss + self.objective.distill_weight * terms["distill"]
        terms["loss"] = loss
        return terms

    def training_step(self, batch, batch_idx):
        terms = self.loss(*batch)
        if self._logging_now():    # Lightning keeps only these steps' values: logging every step costs ~2 ms
            logged = {f"train/{k}": v.detach() for k, v in terms.items()}
            if "bc" in terms and "distill" in terms:
                logged.update({f"train/{k}": v for k, v in self.term_grad_norms(terms).items()})
            self.log_dict(logged, prog_bar=True)
        return terms["loss"]

    def term_grad_norms(self, terms: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The L2 norm, over the trainable parameters, of the gradient each term of the loss contributes
        (weights applied: BC with its auxiliary loss, ``bc_weight``; distillation, ``distill_weight``),
        and distill / BC: how much the distillation term can move the fine-tune. The graph is kept, so
        the step's own backward, and with it training, is unchanged."""
        params = [p for p in self.student.parameters() if p.requires_grad]

        def norm(t: torch.Tensor) -> torch.Tensor:
            grads = torch.autograd.grad(t, params, retain_graph=True, allow_unused=True)
            return torch.sqrt(sum((g.detach().float() ** 2).sum() for g in grads if g is not None))

        o = self.objective
        bc = norm(o.bc_weight * (terms["bc"] + terms.get("aux", 0.0)))
        distill = norm(o.distill_weight * terms["distill"])
        return {"grad_bc": bc, "grad_distill": distill, "grad_ratio": distill / bc.clamp_min(1e-30)}

    def _logging_now(self) -> bool:
        """True at the steps Lightning writes to the log (``trainer.log_every``): the gradient norms cost
        two more backward passes, so they are measured only where they are kept."""
        connector = getattr(getattr(self, "_trainer", None), "_logger_connector", None)
        return bool(connector is not None and connector.should_update_logs)

    def optimizer_step(self, *args, **kwargs) -> None:
        super().optimizer_step(*args, **kwargs)
        self._floor_params()
        if self.ema is not None:      # here, not in on_train_batch_end: a checkpoint of this step must hold it
            self._update_ema()

    @torch.no_grad()
    def _floor_params(self) -> None:
        """Keep each floored parameter (an LSQ step) at or above its floor; count the steps that needed it
        (``floored``, in the fine-tune's summary: 0 means the guard changed nothing)."""
        if self._floors is None:
            special = self._special_params()
            self._floors = [(p, special[id(p)][1]) for p in self.student.parameters()
                            if p.requires_grad and special.get(id(p), (None, None))[1] is not None]
        for p, floor in self._floors:
            if bool((p < floor).any()):
                p.clamp_(min=floor)
                self.floored += 1

    @torch.no_grad()
    def _update_ema(self) -> None:
        t = int(self.ema_updates)
        keep = min(self.ema_decay, (1 + t) / (10 + t))
        for avg, now in zip(self.ema.parameters(), self.student.parameters()):
            if now.requires_grad:
                avg.lerp_(now, 1.0 - keep)
        for avg, now in zip(self.ema.buffers(), self.student.buffers()):
            avg.copy_(now)
        self.ema_updates += 1

    def trained(self) -> nn.Module:
        """The policy this training produced: the weight average if one is kept, else the student."""
        return self.student if self.ema is None else self.ema

    def _special_params(self) -> dict[int, tuple[str, float | None]]:
        """Parameters whose module names a ``param_group`` (e.g. LSQ's steps): id -> (group, floor)."""
        out = {}
        for m in self.student.modules():
            group = getattr(type(m), "param_group", None)
            if group:
                for p in m.parameters(recurse=False):
                    out[id(p)] = (group, getattr(type(m), "param_floor", None))
        return out

    def configure_optimizers(self):
        params = [p for p in self.student.parameters() if p.requires_grad]
        if self.step_lr is not None:   # the quantizer steps in their own group at their own rate
            special = self._special_params()
            groups = [{"params": [p for p in params if id(p) not in special]},
                      {"params": [p for p in params if id(p) in special], "lr": self.step_lr}]
            params = [g for g in groups if g["params"]]
        # fused: one kernel for all parameters instead of ~10 operators each (on CPU ~1 ms of a DMC step)
        opt = torch.optim.Adam(params, lr=self.lr, weight_decay=self.weight_decay, fused=True)
        if self.schedule[:2] == ("constant", 0):
            return opt
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_factor(*self.schedule))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    def train(self, mode: bool = True):
        super().train(mode)
        for frozen in (self.teacher, self.ema):
            if frozen is not None:
                frozen.eval()
        return self


class DemoSteps(Dataset):
    """(observation, action, distillation weight) of every demo step; fetched a whole batch at a time.

    ``shift`` > 0 shifts every image by up to that many pixels (DrQ); ``photometric`` > 0 gives each image
    a random contrast, brightness and noise of that strength (:func:`obs.photometric`). Both draw from a
    generator seeded by the batch's indices: a resumed run sees the very batches an uninterrupted one sees.
    """

    def __init__(self, obs, actions: np.ndarray, weights: np.ndarray, shift: int = 0, seed: int = 0,
                 photometric: float = 0.0, demo: np.ndarray | None = None):
        self.obs, self.actions, self.weights, self.shift, self.seed = obs, actions, weights, shift, seed
        self.photometric, self.demo = photometric, demo    # demo: 1 where a step has an expert action (BC)

    def __len__(self) -> int:
        return length(self.obs)

    def __getitems__(self, idx: list[int]):
        idx = np.asarray(idx)
        obs = take(self.obs, idx)
        if self.shift or self.photometric:   # seeding by 256 indices is ~0.2 ms: only where it is drawn from
            rng = np.random.default_rng([self.seed, *idx.tolist()])
            if self.shift:
                obs = random_shift(obs, self.shift, rng)
            if self.photometric:
                obs = photometric(obs, self.photometric, rng)
        batch = to_tensor(obs), torch.as_tensor(self.actions[idx]), torch.as_tensor(self.weights[idx])
        return batch if self.demo is None else (*batch, torch.as_tensor(self.demo[idx]))


class Draws(Sampler):
    """``total`` indices drawn with replacement from a seeded generator, each pass from draw ``start()`` on.

    The draws come in fixed chunks, so the first k of them are the same whatever ``total`` is. ``start`` is
    asked anew at every pass (:func:`fit` points it at the trainer's step): however Lightning counts the
    epoch a checkpoint interrupted, a resumed run sees the batches an uninterrupted run sees from its step
    on, and a longer budget sees the shorter one's batches first.
    """

    CHUNK = 4096

    def __init__(self, n: int, total: int, seed: int, start: Callable[[], int] = lambda: 0):
        self.n, self.total, self.seed, self.start = n, total, seed, start

    def __iter__(self):
        g = torch.Generator().manual_seed(self.seed)
        chunks = [torch.randint(self.n, (self.CHUNK,), generator=g) for _ in range(-(-self.total // self.CHUNK))]
        start = min(self.start(), self.total)
        return iter(torch.cat(chunks)[start:self.total].tolist()) if chunks else iter([])

    def __len__(self) -> int:
        return self.total


def schedule(train_cfg) -> tuple[str, int, int]:
    return train_cfg.lr_schedule, train_cfg.warmup_steps, train_cfg.steps


def _loader(obs, actions, weights, train_cfg, seed: int, demo: np.ndarray | None = None) -> DataLoader:
    """Batches for ``train_cfg.steps`` steps (from the trainer's step on, once :func:`fit` attaches it)."""
    ds = DemoSteps(obs, actions, weights, train_cfg.augment_shift, seed, train_cfg.augment_photometric, demo)
    b = train_cfg.batch_size
    return DataLoader(ds, batch_size=b, sampler=Draws(len(ds), train_cfg.steps * b, seed), drop_last=True,
                      collate_fn=lambda x: x)


def fit(module: ImitationModule, loader: DataLoader, cfg: Any, train_cfg: Any, out: Path, name: str) -> dict:
    """Train to ``train_cfg.steps`` with checkpoints in ``out/ckpt``; resume from ``last.ckpt``."""
    import sys

    from lightning.pytorch.callbacks import ModelCheckpoint, TQDMProgressBar
    from lightning.pytorch.loggers import CSVLogger

    t = cfg.trainer
    last = out / CHECKPOINT
    ckpt_dir = last.parent
    # no version counter: a continued run (its last.ckpt copied from a shorter run's folder) overwrites
    # last.ckpt rather than writing last-v1.ckpt, so a resume and a further continuation find its state
    ckpt = ModelCheckpoint(dirpath=ckpt_dir, every_n_train_steps=t.checkpoint_every, save_last=True,
                           save_top_k=0, enable_version_counter=False)
    callbacks = [ckpt]
    if t.progress_bar:  # redraw every step on a terminal, ~20 times a run in a log file
        callbacks.append(TQDMProgressBar(refresh_rate=1 if sys.stderr.isatty() else max(train_cfg.steps // 20, 1)))
    trainer = L.Trainer(max_steps=train_cfg.steps, max_epochs=-1, accelerator=t.accelerator, devices=t.devices,
                        strategy=t.strategy, precision=t.precision, callbacks=callbacks,
                        logger=CSVLogger(out, name="logs", version=name), log_every_n_steps=t.log_every,
                        enable_progress_bar=t.progress_bar, enable_model_summary=False, deterministic=True)
    loader.sampler.start = lambda: trainer.global_step * loader.batch_size   # read when each pass begins
    log = out / "logs" / name / "metrics.csv"       # a resumed run's earlier rows, which CSVLogger would drop
    earlier = log.read_text() if log.exists() and last.exists() else None
    log.unlink(missing_ok=True)
    module.student.train()
    with warnings.catch_warnings():   # the frozen FP teacher is in eval mode on purpose
        warnings.filterwarnings("ignore", message=".*module\\(s\\) in eval mode.*")
        # the sampler itself starts each pass at the trainer's step (Draws), and a budget raised past a shorter
        # run's copies that run's checkpoint from its folder: both are intended
        warnings.filterwarnings("ignore", message=".*your dataloader is not resumable.*")
        warnings.filterwarnings("ignore", message=".*The dirpath has changed from.*")
        trainer.fit(module, loader, ckpt_path=str(last) if last.exists() else None)
    if earlier:
        _prepend_rows(log, earlier)
    final = _final_metrics(log, train_cfg.steps) or {k: float(v) for k, v in trainer.callback_metrics.items()}
    return {"steps": int(trainer.global_step), **{k.replace("train/", "final_"): v for k, v in final.items()}}


def _final_metrics(log: Path, steps: int, tail: float = 0.1) -> dict[str, float]:
    """Each logged training term averaged over the last ``tail`` of the run's steps: one batch's loss
    (batch 16) is too noisy to stand for where training ended."""
    import pandas as pd

    if not log.exists():
        return {}
    rows = pd.read_csv(log)
    if "step" not in rows:
        return {}
    rows = rows[rows["step"] >= (1 - tail) * steps]
    return {k: float(rows[k].mean()) for k in rows if k.startswith("train/") and rows[k].notna().any()}


def _prepend_rows(log: Path, earlier: str) -> None:
    """metrics.csv = the earlier rows (before the resumed step) + the new ones, columns united."""
    import io

    import pandas as pd

    new = pd.read_csv(log) if log.exists() else pd.DataFrame()
    old = pd.read_csv(io.StringIO(earlier))
    if len(new) and "step" in old and "step" in new:
        old = old[old["step"] < new["step"].min()]
    pd.concat([old, new], ignore_index=True).to_csv(log, index=False)


def train_fp(cfg: Any, demo_file: Path, out: Path) -> dict:
    from .policies import make_policy
    from .checkpoint import demo_recipe, save_policy

    L.seed_everything(cfg.seed, workers=True, verbose=False)
    d = load_demos(demo_file)
    shape = {k: v.shape[1:] for k, v in d.obs.items()} if isinstance(d.obs, dict) else d.obs.shape[-1]
    policy = make_policy(cfg.policy, shape, d.actions.shape[-1])
    policy.fit_data_stats(d, cfg.policy)   # normaliser, tokenizers: whatever the policy reads off the demos
    module = ImitationModule(policy, Objective(bc_weight=1.0), cfg.trainer.fp.lr, cfg.trainer.fp.weight_decay,
                             schedule=schedule(cfg.trainer.fp), ema_decay=cfg.trainer.fp.ema_decay)
    meta = fit(module, _loader(d.obs, policy.action_targets(d), np.ones(len(d), np.float32), cfg.trainer.fp, cfg.seed),
               cfg, cfg.trainer.fp, out, "fp")
    policy = module.trained().eval()
    save_policy(policy, out / "policy.pt", demo_recipe(cfg.policy, d))
    return {**meta, **action_errors(policy, d)}


def model_bytes(policy: nn.Module) -> int:
    """The policy's weight bytes as a deployment stores them (the paper's model size): weight-only codes at
    their bit width (two 4-bit codes a byte), their zero points likewise, scales, biases and every other
    parameter and buffer at their own dtype. Fake-quant (LSQ) layers count their FP32 weights: what they
    store until an export rounds them."""
    from .quant.awq import WeightOnlyQuantLinear

    total, seen = 0, set()
    for m in policy.modules():
        if isinstance(m, WeightOnlyQuantLinear):
            total += -(-m.codes.numel() * m.bits // 8) + -(-m.zeros.numel() * m.bits // 8) + m.scales.numel() * 4
            seen |= {id(t) for t in (m.codes, m.zeros, m.scales)}
    for t in [*policy.parameters(), *policy.buffers()]:
        if id(t) not in seen and t.is_floating_point():
            total += t.numel() * t.element_size()
            seen.add(id(t))
    return int(total)


@torch.no_grad()
def action_errors(policy: nn.Module, d, reference: nn.Module | None = None, max_states: int = 4096) -> dict:
    """Mean squared action error on (at most ``max_states`` evenly spaced) demo states: ``action_mse``
    against the demo actions and, given a reference policy (the FP teacher), ``action_mse_to_fp``."""
    idx = np.unique(np.linspace(0, len(d) - 1, min(len(d), max_states)).round().astype(int))
    obs = take(d.obs, idx)
    actions = batched_act(policy, obs, 64, desc="action error")
    out = {"action_mse": float((actions - torch.as_tensor(d.actions[idx])).pow(2).mean()),
           "model_bytes": model_bytes(policy)}
    if reference is not None:
        out["action_mse_to_fp"] = float((actions - batched_act(reference, obs, 64, desc="FP actions")).pow(2).mean())
    return out


def train_quantized(cfg: Any, demo_file: Path, fp_dir: Path, ptq_dir: Path, sis_dir: Path | None,
                    out: Path) -> dict:
    """Fine-tune the PTQ policy, made trainable by its quantizer's handler, under the method's objective."""
    from .checkpoint import demo_recipe, finetune_step, load_policy, quantize_step, save_policy
    from .quant.registry import handler
    from .saliency import load_sis, state_weights, top_p_mask

    L.seed_everything(cfg.seed, workers=True, verbose=False)
    m = cfg.method
    d = load_demos(demo_file)
    teacher = load_policy(fp_dir / "policy.pt")
    student = load_policy(ptq_dir / "policy.pt")
    student = handler(cfg.quantizer.name).prepare_finetune(student, cfg.quantizer)   # e.g. LSQ as is, or QLoRA
    sis = load_sis(sis_dir) if sis_dir is not None else None
    weights = state_weights(sis, len(d), m.weighting if m.distill_weight > 0 else "uniform", m.beta, m.p)
    module = ImitationModule(student, Objective(m.bc_weight, m.distill_weight, m.distance),
                             cfg.trainer.finetune.lr, cfg.trainer.finetune.weight_decay,
                             teacher=teacher if m.distill_weight > 0 else None,
                             schedule=schedule(cfg.trainer.finetune), ema_decay=cfg.trainer.finetune.ema_decay,
                             step_lr=cfg.trainer.finetune.step_lr)
    targets, visited = student.action_targets(d), {}
    if m.visit_rounds:
        meta, weights, visited = _fit_with_visits(cfg, module, d, targets, weights, sis, out)
    else:
        meta = fit(module, _loader(d.obs, targets, weights, cfg.trainer.finetune, cfg.seed),
                   cfg, cfg.trainer.finetune, out, "finetune")
    student = module.trained().eval()
    save_policy(student, out / "policy.pt",
                demo_recipe(cfg.policy, d, [quantize_step(cfg.quantizer), finetune_step(cfg.quantizer)]))
    extra = {"weight_mean": float(weights.mean()), "weight_max": float(weights.max()), **visited,
             "floored_updates": int(module.floored)}    # quantizer steps lifted back to their floor (0: none)
    if sis is not None and m.weighting == "sis":
        extra["sis_threshold"] = top_p_mask(sis, m.p)[1]
    return {**meta, **extra, **action_errors(student, d, teacher.eval())}


def _fit_with_visits(cfg: Any, module: ImitationModule, d, targets: np.ndarray, weights: np.ndarray,
                     sis: np.ndarray | None, out: Path) -> tuple[dict, np.ndarray, dict]:
    """The fine-tune in ``method.visit_rounds`` + 1 parts, the states the student visits before each part
    after the first joining the distillation term (:mod:`visits`). Returns fit's summary, every state's
    weight and the visits' summary (states and the student's return in each round: training episodes, not
    an evaluation)."""
    import dataclasses

    from .visits import load_or_play, segment_ends, visit_weights

    train_cfg, teacher = cfg.trainer.finetune, module.teacher
    demo_obs = np.asarray(d.obs, np.float32)
    obs, acts, w, demo = [demo_obs], [np.asarray(targets, np.float32)], [weights], [np.ones(len(d), np.float32)]
    summary: dict = {}
    meta: dict = {}
    for r, end in enumerate(segment_ends(train_cfg.steps, cfg.method.visit_rounds)):
        if r > 0:     # the student as it stands after the part before (a resumed run: as its checkpoint restored it)
            v = load_or_play(cfg, module.trained(), r, out)
            with torch.no_grad():
                acts.append(teacher.act(torch.as_tensor(v["obs"])).numpy())   # no BC there: a finite stand-in
            obs.append(v["obs"])
            w.append(visit_weights(cfg, teacher, demo_obs, v["obs"], sis))
            demo.append(np.zeros(len(v["obs"]), np.float32))
            summary |= {f"visit_states_{r}": len(v["obs"]), f"visit_return_{r}": float(v["returns"].mean())}
        part = dataclasses.replace(train_cfg, steps=end)
        loader = _loader(np.concatenate(obs), np.concatenate(acts), np.concatenate(w), part, cfg.seed,
                         np.concatenate(demo))
        meta = fit(module, loader, cfg, part, out, "finetune")
    return meta, np.concatenate(w), summary

"""SAC in plain torch for state-based experts: stable-baselines3's SAC update, several times faster.

The algorithm and defaults are SB3's (Haarnoja et al. 2018 with the learned temperature): uniform random
actions for ``learning_starts`` steps; then per env step one update of batch ``batch_size``: the
temperature (target entropy -|A|, log alpha from 0), the twin critics (0.5 x the sum of their MSEs to
r + gamma (1 - terminated) (min Q_target(s', a') - alpha log pi(a'|s'))), the actor (alpha log pi - min Q)
and the Polyak target (tau 0.005); a tanh-squashed Gaussian actor, log std clipped to [-20, 2], Adam
3e-4 everywhere, ``net_arch`` hidden layers for the actor and for each critic. What differs is the
loop, not the learning: the two critics are one batched network (``baddbmm``), Adam is fused, the
replay buffer is preallocated tensors and there is no callback, logger or wrapper per step.
Three options leave SB3's algorithm, each off by default: ``target_entropy`` (the temperature's goal),
``n_step`` (the critics' target sums n rewards of the episode before it bootstraps, as DrQ-v2 does; the
sum stops at the episode's end, and a terminal transition bootstraps nothing) and ``stand_margin``
(hopper-stand: the critics learn from the stand term with a margin below 0.6 m; the greedy curve and the
record keep the task's reward), which ``stand_margin_decay`` lowers to the task's own over a span of steps,
recomputing every stored reward from the states' heights (:func:`stand_margin_at`).

Resumable and exactly so: the state (networks, optimizers, replay buffer, generators, step) is saved
under ``ckpt/`` at the end of the first episode after every ``checkpoint_every`` steps, and episode i
resets from seed (seed, i); so a resumed run, and a raised budget continued from a shorter one's state
(the buffer keeps every transition), is the run made in one go.
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

LOG_STD = (-20.0, 2.0)
GAMMA, TAU = 0.99, 0.005
MARGIN_BLOCK = 1000     # env steps a decaying stand margin holds before the buffer's rewards are recomputed


def stand_margin_at(cfg: Any, step: int) -> float:
    """The stand margin in effect at env step ``step``: ``stand_margin``, falling linearly from
    ``stand_margin_decay``'s start to 0 at its end, evaluated at the start of each MARGIN_BLOCK steps."""
    margin, decay = float(getattr(cfg, "stand_margin", 0.0) or 0.0), getattr(cfg, "stand_margin_decay", None)
    if not decay:
        return margin
    start, end = decay
    block = step // MARGIN_BLOCK * MARGIN_BLOCK
    return margin * min(1.0, max(0.0, (end - block) / (end - start)))


class Actor(nn.Module):
    """obs -> tanh-squashed Gaussian over [-1, 1]^A (scaled to the env's bounds by the caller)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int]):
        super().__init__()
        layers, d = [], obs_dim
        for h in hidden:
            layers += [nn.Linear(d, h), nn.ReLU()]
            d = h
        self.body = nn.Sequential(*layers)
        self.mu, self.log_std = nn.Linear(d, act_dim), nn.Linear(d, act_dim)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.body(obs)
        return self.mu(h), self.log_std(h).clamp(*LOG_STD)

    def sample(self, obs: torch.Tensor, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """A squashed sample and its log-probability (the tanh change of variables included)."""
        return self.squash(obs, torch.randn((len(obs), self.mu.out_features), generator=gen))

    def squash(self, obs: torch.Tensor, eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`sample` with its standard normal draws ``eps`` (B, A) given."""
        mu, log_std = self(obs)
        u = mu + log_std.exp() * eps
        logp = (-0.5 * ((u - mu) / log_std.exp()).pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        logp = logp - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)   # log(1 - tanh(u)^2), stably
        return torch.tanh(u), logp

    @torch.no_grad()
    def greedy(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self(obs)[0])


class TwinCritic(nn.Module):
    """``n`` independent Q networks on (obs, action), evaluated together: (B, in) -> (n, B)."""

    def __init__(self, in_dim: int, hidden: list[int], n: int = 2):
        super().__init__()
        dims = [in_dim, *hidden, 1]
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for a, b in zip(dims[:-1], dims[1:]):
            nets = [nn.Linear(a, b) for _ in range(n)]   # each critic initialised as its own nn.Linear
            self.weights.append(nn.Parameter(torch.stack([m.weight.detach().T for m in nets])))
            self.biases.append(nn.Parameter(torch.stack([m.bias.detach()[None] for m in nets])))

    def forward(self, x: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """``frozen``: through detached weights (a loss that moves only what feeds ``x``)."""
        h = x.expand(self.weights[0].shape[0], *x.shape)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(b.detach(), h, w.detach()) if frozen else torch.baddbmm(b, h, w)
            if i < len(self.weights) - 1:
                h = F.relu(h)
        return h.squeeze(-1)


def critic_loss(actor: Actor, critic: TwinCritic, target: TwinCritic, obs, act, rew, nxt, term, discount, alpha,
                eps_next) -> torch.Tensor:
    """The twin critics' loss: 0.5 x the sum of their MSEs to the soft target, the next action drawn with
    ``eps_next``."""
    with torch.no_grad():
        a_next, logp_next = actor.squash(nxt, eps_next)
        q_next = target(torch.cat([nxt, a_next], -1)).min(0).values - alpha * logp_next
        y = rew + (1 - term) * discount * q_next
    q = critic(torch.cat([obs, act], -1))
    return 0.5 * (q - y).pow(2).mean(-1).sum()


def actor_loss(actor: Actor, critic: TwinCritic, obs, alpha, eps) -> tuple[torch.Tensor, torch.Tensor]:
    """The actor's loss (alpha log pi - min Q, the critics frozen) and its samples' log-probabilities."""
    a_pi, logp = actor.squash(obs, eps)
    return (alpha * logp - critic(torch.cat([obs, a_pi], -1), frozen=True).min(0).values).mean(), logp.detach()


class LeanSac:
    """The learner: networks, optimizers, replay buffer and generators; ``state_dict`` is all of it."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: Any, capacity: int):
        torch.manual_seed(cfg.seed)
        self.cfg, self.act_dim = cfg, act_dim
        target = getattr(cfg, "target_entropy", None)          # the temperature's goal; SB3's -|A| unless set
        self.target_entropy = -float(act_dim) if target is None else float(target)
        hidden = list(cfg.net_arch)
        self.actor = Actor(obs_dim, act_dim, hidden)
        self.critic = TwinCritic(obs_dim + act_dim, hidden)
        self.target = TwinCritic(obs_dim + act_dim, hidden).requires_grad_(False)
        self.target.load_state_dict(self.critic.state_dict())
        self.log_alpha = torch.zeros((), requires_grad=True)
        lr = cfg.learning_rate
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr, fused=True)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr, fused=True)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr)
        self.gen = torch.Generator().manual_seed(cfg.seed)               # batches and actor noise
        self.explore = np.random.default_rng([cfg.seed, 1])              # the random warm-up actions
        self.buf = {k: torch.zeros((capacity, d)) for k, d in
                    (("obs", obs_dim), ("act", act_dim), ("next", obs_dim))}
        self.buf |= {"rew": torch.zeros(capacity), "term": torch.zeros(capacity), "last": torch.zeros(capacity)}
        if getattr(cfg, "stand_margin_decay", None):    # the reward's terms, to recompute it at a new margin
            self.buf |= {"height": torch.zeros(capacity), "control": torch.zeros(capacity)}
        self.margin = None                               # the margin the stored rewards were computed at
        self.n_step = int(getattr(cfg, "n_step", None) or 1)
        self.size, self.steps, self.episodes = 0, 0, 0

    # -- acting and storing
    def action(self, obs: np.ndarray) -> np.ndarray:
        """The behaviour action in [-1, 1]: uniform during the warm-up, then a sample of the actor."""
        if self.steps < self.cfg.learning_starts:
            return self.explore.uniform(-1, 1, self.act_dim).astype(np.float32)
        with torch.no_grad():
            return self.actor.sample(torch.as_tensor(obs, dtype=torch.float32)[None], self.gen)[0][0].numpy()

    def store(self, obs, act, rew: float, nxt, terminated: bool, last: bool = False, **terms: float) -> None:
        """One transition; ``last``: the episode's final one (terminated or truncated), where n-step sums stop;
        ``terms``: further per-transition values the buffer holds (a decaying margin's height and control)."""
        if self.size == len(self.buf["rew"]):
            self.grow(2 * self.size)
        i = self.size
        self.buf["obs"][i], self.buf["act"][i], self.buf["next"][i] = (torch.as_tensor(obs), torch.as_tensor(act),
                                                                        torch.as_tensor(nxt))
        self.buf["rew"][i], self.buf["term"][i], self.buf["last"][i] = float(rew), float(terminated), float(last)
        for k, v in terms.items():
            self.buf[k][i] = float(v)
        self.size += 1

    def relabel(self, margin: float) -> None:
        """Every stored reward recomputed at stand margin ``margin`` from its state's height and control."""
        n = self.size
        rew = hopper_stand_rewards(self.buf["height"][:n].numpy(), self.buf["control"][:n].numpy(), margin)
        self.buf["rew"][:n] = torch.from_numpy(rew)
        self.margin = margin

    def grow(self, capacity: int) -> None:
        for k, v in self.buf.items():
            if capacity > len(v):
                self.buf[k] = torch.cat([v, v.new_zeros((capacity - len(v), *v.shape[1:]))])

    # -- learning
    def n_step_targets(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """For transitions ``idx``: the discounted sum of up to ``n_step`` rewards within the episode (fewer at
        its end or the buffer's newest transition), the state it bootstraps from, whether that one terminated,
        and the bootstrap's discount gamma^m."""
        n = self.n_step
        j = idx[:, None] + torch.arange(n)                                   # (B, n) the transitions summed
        stored = j.clamp(max=self.size - 1)                                  # past the newest: masked below
        ended = torch.cumsum(self.buf["last"][stored], 1)
        keep = (j < self.size) & (torch.cat([torch.zeros_like(ended[:, :1]), ended[:, :-1]], 1) == 0)
        m = keep.sum(1)                                                      # >= 1: the transition itself
        rew = (self.buf["rew"][stored] * GAMMA ** torch.arange(n) * keep).sum(1)
        end = idx + m - 1
        return rew, self.buf["next"][end], self.buf["term"][end], GAMMA ** m.to(rew.dtype)

    def update(self) -> None:
        """One update: the critics, then the actor against the updated critics, then the temperature (whose
        loss reads only the actor's log-probabilities, so its step may follow the others'), then the target."""
        idx = torch.randint(self.size, (self.cfg.batch_size,), generator=self.gen)
        obs, act = self.buf["obs"][idx], self.buf["act"][idx]
        if self.n_step == 1:
            nxt, rew, term, discount = self.buf["next"][idx], self.buf["rew"][idx], self.buf["term"][idx], GAMMA
        else:
            rew, nxt, term, discount = self.n_step_targets(idx)
        eps, eps_next = (torch.randn((len(idx), self.act_dim), generator=self.gen) for _ in range(2))
        alpha = self.log_alpha.detach().exp()          # this update's temperature: the one before its own step
        loss = critic_loss(self.actor, self.critic, self.target, obs, act, rew, nxt, term, discount, alpha, eps_next)
        self.opt_critic.zero_grad(set_to_none=True)
        loss.backward()
        self.opt_critic.step()
        loss, logp = actor_loss(self.actor, self.critic, obs, alpha, eps)
        self.opt_actor.zero_grad(set_to_none=True)
        loss.backward()
        self.opt_actor.step()
        alpha_loss = -(self.log_alpha * (logp + self.target_entropy)).mean()
        self.opt_alpha.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.opt_alpha.step()
        with torch.no_grad():
            torch._foreach_lerp_(list(self.target.parameters()), list(self.critic.parameters()), TAU)

    # -- state
    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "target": self.target.state_dict(), "log_alpha": self.log_alpha.detach().clone(),
                "opt": [o.state_dict() for o in (self.opt_actor, self.opt_critic, self.opt_alpha)],
                "gen": self.gen.get_state(), "explore": self.explore.bit_generator.state,
                "buf": {k: v[:self.size].clone() for k, v in self.buf.items()},
                "size": self.size, "steps": self.steps, "episodes": self.episodes}

    def load_state_dict(self, s: dict) -> None:
        self.actor.load_state_dict(s["actor"])
        self.critic.load_state_dict(s["critic"])
        self.target.load_state_dict(s["target"])
        with torch.no_grad():
            self.log_alpha.copy_(s["log_alpha"])
        for o, st in zip((self.opt_actor, self.opt_critic, self.opt_alpha), s["opt"]):
            o.load_state_dict(st)
        self.gen.set_state(s["gen"])
        self.explore.bit_generator.state = s["explore"]
        self.grow(s["size"])
        for k, v in s["buf"].items():         # a state from before "last" leaves it 0 (read by n_step > 1 only)
            self.buf[k][:len(v)] = v
        self.size, self.steps, self.episodes = s["size"], s["steps"], s["episodes"]


def episode_seed(seed: int, episode: int) -> int:
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


class Scaled:
    """The actor's [-1, 1] actions mapped onto the action bounds ``low``, ``high`` (DMC's are [-1, 1] already)."""

    def __init__(self, low: np.ndarray, high: np.ndarray):
        self.low, self.high = np.asarray(low, np.float32), np.asarray(high, np.float32)

    def __call__(self, a: np.ndarray) -> np.ndarray:
        return self.low + (np.asarray(a, np.float32) + 1) * 0.5 * (self.high - self.low)


STATE = Path("ckpt") / "sac.pt"
CURVE = "curve.csv"       # steps, episodes, seconds, return_mean, return_std: the greedy return at each saved state
CURVE_SEED = 20_000       # its episodes' seeds (the final record's are 10_000 + i): a stop on them leaves it unbiased


def greedy_act(actor: Actor, scale: Scaled):
    """The actor's deterministic action in the env's bounds, ``act(obs) -> action``."""
    def act(obs: np.ndarray) -> np.ndarray:
        return scale(actor.greedy(torch.as_tensor(np.asarray(obs, np.float32).reshape(-1))[None])[0].numpy())
    return act


def greedy_return(sac: LeanSac, env_factory, scale, episodes: int) -> tuple[float, float]:
    """The deterministic actor's mean and std return over ``episodes`` episodes of the curve's own seeds."""
    act = greedy_act(sac.actor, scale)
    r = [episode_return(act, env_factory(None), CURVE_SEED + i) for i in range(episodes)]
    return float(np.mean(r)), float(np.std(r))


def read_curve(out: Path) -> list[dict]:
    """The learning curve of a training in ``out``: one row per saved state, a resumed run's repeats dropped."""
    f = out / CURVE
    if not f.exists():
        return []
    rows = {}
    for line in f.read_text().splitlines()[1:]:
        steps, episodes, seconds, mean, std = line.split(",")
        rows[int(steps)] = {"steps": int(steps), "episodes": int(episodes), "seconds": float(seconds),
                            "return_mean": float(mean), "return_std": float(std)}
    return [rows[k] for k in sorted(rows)]


def train_lean_sac(env_factory, cfg: Any, out: Path, threads: int = 1) -> dict:
    """Train to ``cfg.total_steps`` env steps into ``out`` (``expert.pt``), resuming from ``out/ckpt``."""
    from tqdm.auto import tqdm

    torch.set_num_threads(threads)
    env = env_factory(cfg.seed)
    obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    sac = LeanSac(obs_dim, act_dim, cfg, capacity=cfg.total_steps)
    state = out / STATE
    if state.exists():
        sac.load_state_dict(torch.load(state, weights_only=False))
    start, scale = sac.steps, Scaled(env.action_space.low, env.action_space.high)

    def save() -> None:
        state.parent.mkdir(parents=True, exist_ok=True)
        torch.save(sac.state_dict(), state.with_suffix(".tmp"))
        state.with_suffix(".tmp").replace(state)

    curve = read_curve(out)
    t0 = time.perf_counter() - (curve[-1]["seconds"] if curve else 0.0)     # seconds of training, resumes included

    def log_curve() -> float:
        """The greedy return at this state, appended to curve.csv (evaluated on envs of its own: training's
        env, generators and buffer are untouched, so the run is the one made without it)."""
        mean, std = greedy_return(sac, env_factory, scale, cfg.eval_episodes)
        f = out / CURVE
        head = "" if f.exists() else "steps,episodes,seconds,return_mean,return_std\n"
        with f.open("a") as fh:
            fh.write(head + f"{sac.steps},{sac.episodes},{time.perf_counter() - t0:.1f},{mean:.3f},{std:.3f}\n")
        return mean

    bar = tqdm(total=cfg.total_steps, initial=sac.steps, desc=f"expert {out.name}", unit="step", mininterval=5)
    next_save = (sac.steps // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    target = getattr(cfg, "target_return", None)
    reached = target is not None and any(r["return_mean"] >= target for r in curve)
    margin, decays = float(getattr(cfg, "stand_margin", 0.0) or 0.0), bool(getattr(cfg, "stand_margin_decay", None))
    while sac.steps < cfg.total_steps and not reached:
        obs, _ = env.reset(seed=episode_seed(cfg.seed, sac.episodes))
        done = False
        while not done and sac.steps < cfg.total_steps:
            a = sac.action(obs)
            nxt, r, term, trunc, _ = env.step(scale(a))
            terms = {}
            if decays:      # the stored rewards follow the margin of the step's block
                if sac.margin != (m := stand_margin_at(cfg, sac.steps)):
                    sac.relabel(m)
                # as the buffer holds them (float32), so a recomputed reward is the stored one, bit for bit
                terms = dict(zip(("height", "control"), map(np.float32, hopper_stand_terms(env.physics))))
                r = float(hopper_stand_rewards(terms["height"], terms["control"], m))
            elif margin:    # the reward the critics learn from (the curve's envs keep the task's)
                r = hopper_stand_reward(env.physics, margin)
            sac.store(obs, a, r, nxt, term, last=term or trunc or sac.steps + 1 >= cfg.total_steps, **terms)
            sac.steps += 1
            if sac.steps >= cfg.learning_starts and sac.steps % cfg.train_freq == 0:
                for _ in range(cfg.gradient_steps):
                    sac.update()
            obs, done = nxt, term or trunc
            bar.update(1)
        if done:
            sac.episodes += 1
        # the state is kept at episodes' ends only, so a resumed run, or a raised budget continued from this
        # one (DMC's budgets are whole episodes), starts the next episode as the run made in one go does
        if done and (sac.steps >= next_save or sac.steps >= cfg.total_steps):
            save()
            mean = log_curve()
            reached = target is not None and mean >= target
            next_save = (sac.steps // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    bar.close()
    torch.save({"actor": sac.actor.state_dict(), "obs_dim": obs_dim, "act_dim": act_dim,
                "net_arch": list(cfg.net_arch), "low": scale.low, "high": scale.high}, out / "expert.pt")
    expert = load_lean_sac(out)
    returns = [episode_return(expert, env_factory(None), 10_000 + i) for i in range(cfg.eval_episodes)]
    return {"expert_return_mean": float(np.mean(returns)), "expert_return_std": float(np.std(returns)),
            "expert_returns": [float(r) for r in returns], "steps": int(sac.steps), "started_at_step": int(start),
            "episodes": int(sac.episodes), "reached_target": bool(reached)}


def load_lean_sac(path: Path):
    """The trained actor's deterministic action, ``act(obs) -> action`` in the env's bounds."""
    s = torch.load(path / "expert.pt", weights_only=False)
    actor = Actor(s["obs_dim"], s["act_dim"], s["net_arch"])
    actor.load_state_dict(s["actor"])
    actor.eval()
    return greedy_act(actor, Scaled(s["low"], s["high"]))


from .base import Expert, register_expert  # noqa: E402
from .dmc import hopper_stand_reward, hopper_stand_rewards, hopper_stand_terms  # noqa: E402
from .sac_expert import episode_return  # noqa: E402


@register_expert("lean_sac")
class LeanSacExpert(Expert):
    """SAC in plain torch on the domain's env (state vectors), resumable in its stage folder."""

    state = ("ckpt", CURVE)   # a raised budget continues the state and the learning curve (its clock too)

    def train(self, cfg, domain, out: Path) -> dict:
        return train_lean_sac(lambda seed: domain.make_env(cfg.env, seed), cfg.expert, out, threads=cfg.trainer.threads)

    def load(self, cfg, path: Path, env):
        return load_lean_sac(path)

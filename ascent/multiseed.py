"""Many seeds at the price of one: K independent agents trained in one process, batched.

Every tensor gains a leading seed axis K. Seed k's networks start from exactly the weights a
single run with seed k would start from (built by ``ActorCritic`` under ``torch.manual_seed(k)``)
and are stored stacked, ``[K, in, out]``, so one ``baddbmm`` runs all K forward passes. The
K agents stay independent because nothing mixes across the seed axis:

- each seed's loss is a mean over its own samples, and the total is their *sum*, so the gradient
  of seed k's parameters is seed k's gradient alone;
- Adam and RMSprop are elementwise, so one optimiser over stacked parameters is K optimisers;
- gradient-norm clipping, advantage normalisation and minibatch shuffling are done per seed;
- the K*N environments step together, seed k owning envs [k*N, (k+1)*N); Gymnasium envs get a
  seed each, ascent's native envs draw their resets from one stream seeded by all the seeds.

Results are those of K independent runs in distribution, not bit for bit: the action-sampling
noise and the native envs' resets of all seeds come from shared generators (independent draws,
but not the ones a single run with seed k would make), so seed k of a batched run and a single
run with seed k share their initial weights, not their trajectories.
Supported: REINFORCE (each env's first complete episode per batch, masked per seed), A2C and
PPO (without target_kl, whose per-seed early stop would desynchronise the shared optimiser
step). TRPO is not batched: its conjugate-gradient solve and backtracking line search make
data-dependent, per-seed decisions (how many CG steps, which step fraction is accepted) that
do not map onto one stacked update; run it once per seed. The step budget counts, per seed,
every env step taken, including REINFORCE's steps after an env's first episode.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ascent.build import build_policy, resolve_device
from ascent.build import versions as _versions
from ascent.checkpoint import save_model
from ascent.config import capped, make_config, to_toml
from ascent.distributions import (
    categorical_log_prob_entropy,
    gaussian_log_prob_entropy,
    sample_categorical,
    sample_gaussian,
)
from ascent.envs import make_env
from ascent.errors import AscentError
from ascent.logging import CsvLog, Progress
from ascent.losses import approx_kl, clipped_surrogate_loss, policy_gradient_loss, value_loss
from ascent.networks import ACTIVATIONS
from ascent.policy import ActorCritic
from ascent.returns import discounted_returns, gae

__all__ = ["BatchedActorCritic", "train_seeds", "MultiSeedResult"]


class BatchedMLP(nn.Module):
    """K independent MLPs as stacked weights; input ``[K, B, in]``, output ``[K, B, out]``."""

    def __init__(self, nets: list[nn.Sequential], activation: str) -> None:
        super().__init__()
        linears = [[m for m in net if isinstance(m, nn.Linear)] for net in nets]
        self.weights = nn.ParameterList(
            nn.Parameter(torch.stack([ls[i].weight.detach().T for ls in linears])) for i in range(len(linears[0]))
        )
        self.biases = nn.ParameterList(
            nn.Parameter(torch.stack([ls[i].bias.detach()[None] for ls in linears])) for i in range(len(linears[0]))
        )
        self.act = ACTIVATIONS[activation]()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = len(self.weights)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if i < n - 1:
                x = self.act(x)
        return x

    def unstack(self, k: int, net: nn.Sequential) -> None:
        """Copy seed k's weights into a plain ``mlp()``."""
        linears = [m for m in net if isinstance(m, nn.Linear)]
        with torch.no_grad():
            for lin, w, b in zip(linears, self.weights, self.biases):
                lin.weight.copy_(w[k].T)
                lin.bias.copy_(b[k, 0])


class BatchedActorCritic(nn.Module):
    def __init__(self, policies: list[ActorCritic], activation: str) -> None:
        super().__init__()
        self.action = policies[0].action
        self.actor = BatchedMLP([p.actor for p in policies], activation)
        has_critic = policies[0].critic is not None
        self.critic = BatchedMLP([p.critic for p in policies], activation) if has_critic else None  # type: ignore[misc]
        self.gaussian = self.action.kind == "box"
        if self.gaussian:
            self.log_std = nn.Parameter(torch.stack([p.head.log_std.detach()[None] for p in policies]))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        if self.critic is None:
            return torch.zeros(obs.shape[:-1], device=obs.device)
        return self.critic(obs).squeeze(-1)

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.actor(obs)
        return sample_gaussian(out, self.log_std) if self.gaussian else sample_categorical(out)

    def log_prob_entropy(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # Closed forms, not torch.distributions objects: with them, benchmarks/multiseed.py took
        # 54 s instead of 43 s for 16 seeds.
        out = self.actor(obs)
        if self.gaussian:
            return gaussian_log_prob_entropy(out, self.log_std, actions)
        return categorical_log_prob_entropy(out, actions)

    def export(self, k: int, policy: ActorCritic) -> ActorCritic:
        self.actor.unstack(k, policy.actor)
        if self.critic is not None:
            self.critic.unstack(k, policy.critic)  # type: ignore[arg-type]
        if self.gaussian:
            with torch.no_grad():
                policy.head.log_std.copy_(self.log_std[k, 0])
        return policy


def _per_seed_clip(params: list[nn.Parameter], max_norm: float) -> torch.Tensor:
    """Clip each seed's gradient to ``max_norm`` separately; returns the K norms before clipping."""
    sq = torch.stack([p.grad.pow(2).reshape(p.shape[0], -1).sum(1) for p in params if p.grad is not None]).sum(0)
    norms = torch.sqrt(sq)
    if max_norm > 0:
        scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
        for p in params:
            if p.grad is not None:
                p.grad.mul_(scale.view(-1, *([1] * (p.grad.ndim - 1))))
    return norms


def _norm_per_seed(x: torch.Tensor) -> torch.Tensor:
    return (x - x.mean(1, keepdim=True)) / (x.std(1, keepdim=True) + 1e-8)


def _losses(model: BatchedActorCritic, mb: dict[str, torch.Tensor], cfg: Any, clip: float) -> tuple[torch.Tensor, dict]:
    """[K] losses of A2C or PPO for one minibatch of every seed (each seed's own mean)."""
    logp, entropy = model.log_prob_entropy(mb["obs"], mb["actions"])
    values = model.value(mb["obs"])
    adv = _norm_per_seed(mb["adv"]) if cfg.normalize_advantages else mb["adv"]
    if cfg.algo == "ppo":
        pg, ratio = clipped_surrogate_loss(logp, mb["logp"], adv, clip, dim=1)
        vf = value_loss(values, mb["returns"], mb["values"], cfg.clip_range_vf, dim=1)
        with torch.no_grad():
            kl = approx_kl(logp - mb["logp"], dim=1)
            clipfrac = ((ratio - 1).abs() > clip).float().mean(1)
    else:
        pg = policy_gradient_loss(logp, adv, dim=1)
        vf = value_loss(values, mb["returns"], dim=1)
        kl = clipfrac = torch.zeros(adv.shape[0])
    ent = entropy.mean(1)
    loss = pg + cfg.vf_coef * vf - cfg.ent_coef * ent
    return loss, {"loss/policy": pg.detach(), "loss/value": vf.detach(), "policy/entropy": ent.detach(),
                  "policy/approx_kl": kl, "policy/clip_fraction": clipfrac}


class MultiSeedResult:
    def __init__(self, run_dir: Path, seeds: list[int], final_avg100: list[float | None], seconds: float,
                 steps: int) -> None:
        self.run_dir, self.seeds, self.final_avg100, self.train_seconds, self.steps = (
            run_dir, seeds, final_avg100, seconds, steps)

    @property
    def seed_dirs(self) -> list[Path]:
        return [self.run_dir / f"seed_{s}" for s in self.seeds]

    def __str__(self) -> str:
        done = [a for a in self.final_avg100 if a is not None]
        return (f"{len(self.seeds)} seeds batched: {self.steps:,} steps each in {self.train_seconds:.1f} s "
                f"({self.steps * len(self.seeds) / max(self.train_seconds, 1e-9):,.0f} steps/s in all); "
                f"final 100-episode averages {', '.join(f'{a:.0f}' for a in done)}; run directory {self.run_dir}")


def train_seeds(
    algo: str,
    env_id: str,
    seeds: int | list[int],
    *,
    steps: int | None = None,
    out: str | Path,
    overrides: dict[str, Any] | None = None,
    preset: str | None = "auto",
    device: str | None = None,
    progress: bool = True,
) -> MultiSeedResult:
    """Train K independent agents batched in one process; ``out/seed_k`` is a normal run directory."""
    if algo not in ("reinforce", "a2c", "ppo"):
        raise AscentError(f"batched multi-seed training supports reinforce, a2c and ppo, not {algo!r}; "
                          "run other algorithms once per seed")
    seed_list = list(range(seeds)) if isinstance(seeds, int) else list(seeds)
    if len(seed_list) < 1 or len(set(seed_list)) != len(seed_list):
        raise AscentError(f"seeds must be distinct and at least one, got {seed_list}")
    values = dict(overrides or {})
    if steps is not None:
        values["total_steps"] = steps
    if device is not None:
        values["device"] = device
    cfg = capped(make_config(algo, env_id, values, preset=preset))
    if getattr(cfg, "target_kl", 0) > 0:
        raise AscentError("target_kl is not supported with batched seeds (a per-seed early stop); set target_kl=0")
    if getattr(cfg, "normalize", "advantages") == "returns":
        raise AscentError("normalize='returns' is not batched over seeds; use normalize='advantages' or 'none'")
    if cfg.normalize_obs or cfg.scale_rewards:
        raise AscentError("normalize_obs and scale_rewards are not yet batched over seeds; turn them off")
    dev = resolve_device(cfg.device)
    torch.set_num_threads(cfg.torch_threads)
    K, N = len(seed_list), cfg.num_envs
    run_dir = Path(out)
    if run_dir.exists() and any(run_dir.iterdir()):
        raise AscentError(f"run directory {run_dir} is not empty; choose another --out")
    env = make_env(cfg.env_id, K * N, backend=cfg.env_backend, vector_mode=cfg.vector_mode, device=dev,
                   env_kwargs=cfg.env_kwargs)
    try:
        if env.action.kind not in ("discrete", "box") or env.image is not None:
            what = "image observations" if env.image is not None else f"{env.action.kind} actions"
            raise AscentError(f"batched multi-seed training supports vector observations with Discrete or Box "
                              f"actions, not {what}; run {cfg.env_id} once per seed")
        return _run(cfg, seed_list, env, dev, run_dir, progress)
    finally:
        env.close()


def _run(cfg: Any, seed_list: list[int], env: Any, dev: torch.device, run_dir: Path, show: bool) -> MultiSeedResult:
    K, N = len(seed_list), cfg.num_envs
    singles = []
    for s in seed_list:
        torch.manual_seed(s)  # seed k starts exactly where a single run with seed k would
        singles.append(build_policy(replace(cfg, seed=s), env.obs_dim, env.action))
    model = BatchedActorCritic(singles, cfg.activation).to(dev)
    params = list(model.parameters())
    episodic = cfg.rollout == "episodes"  # REINFORCE: each env's first complete episode per batch
    if cfg.algo == "a2c" and cfg.optimizer == "rmsprop":
        opt: torch.optim.Optimizer = torch.optim.RMSprop(params, lr=cfg.lr, alpha=0.99, eps=1e-5)
    elif episodic:
        opt = torch.optim.Adam(params, lr=cfg.lr)  # as the single-run REINFORCE
    else:
        opt = torch.optim.Adam(params, lr=cfg.lr, eps=1e-5)
    torch.manual_seed(seed_list[0] * 7919 + K)
    obs = env.reset(seed=[s * 100_003 + i for s in seed_list for i in range(N)])
    run_dir.mkdir(parents=True, exist_ok=True)
    logs: list[CsvLog] = []
    up_logs: list[CsvLog] = []
    recents: list[list[float]] = []
    for s in seed_list:
        d = run_dir / f"seed_{s}"
        d.mkdir()
        (d / "config.toml").write_text(to_toml(replace(cfg, seed=s)))
        (d / "run.json").write_text(json.dumps({"algo": cfg.algo, "env_id": cfg.env_id, "batched_seeds": seed_list,
                                                "versions": _versions(dev)}, indent=1))
        logs.append(CsvLog(d / "episodes.csv", ["step", "episode", "return", "length", "time"]))
        up_logs.append(CsvLog(d / "updates.csv"))
        recents.append([])
    ep_ret = torch.zeros(K * N, dtype=torch.float64)
    ep_len = torch.zeros(K * N, dtype=torch.int64)
    episodes = [0] * K
    steps, updates = 0, 0
    bar = Progress(enabled=show)
    start = time.perf_counter()
    act_shape = () if env.action.kind == "discrete" else env.action.shape
    while steps < cfg.total_steps:
        progress = steps / cfg.total_steps
        buf: dict[str, list[torch.Tensor]] = {
            k: [] for k in ("obs", "act", "logp", "rew", "term", "trunc", "next", "valid")}
        open_ = torch.ones(K * N, dtype=torch.bool, device=dev)
        if episodic:
            obs = env.reset()
            ep_ret.zero_()
            ep_len.zero_()
        pending: list[list[dict]] = [[] for _ in range(K)]  # episode rows, written once per update
        with torch.no_grad():
            t = 0
            while True:
                o = obs.view(K, N, -1)
                action, logp = model.sample(o)
                step = env.step(action.reshape(K * N, *act_shape))
                done = step.terminated | step.truncated
                ep_ret += step.reward.cpu().double()
                ep_len += 1
                if bool(done.any()):
                    for i in torch.nonzero(done & open_).squeeze(-1).tolist():
                        k = i // N
                        episodes[k] += 1
                        recents[k].append(float(ep_ret[i]))
                        pending[k].append({"step": steps + (t + 1) * N, "episode": episodes[k],
                                           "return": float(ep_ret[i]), "length": int(ep_len[i]),
                                           "time": round(time.perf_counter() - start, 4)})
                    ep_ret[done.cpu()] = 0.0
                    ep_len[done.cpu()] = 0
                for key, v in (("obs", o), ("act", action), ("logp", logp), ("rew", step.reward.view(K, N)),
                               ("term", step.terminated.view(K, N)), ("trunc", step.truncated.view(K, N)),
                               ("next", step.next_obs.view(K, N, -1)), ("valid", open_.view(K, N))):
                    buf[key].append(v)
                obs = step.obs
                t += 1
                if episodic:
                    open_ = open_ & ~done
                    if not bool(open_.any()):
                        break
                elif t >= cfg.num_steps:
                    break
            ro = {k: torch.stack(v) for k, v in buf.items()}  # [T, K, N, ...]
            T = t
            values = model.value(ro["obs"].transpose(0, 1).reshape(K, T * N, -1)).view(K, T, N).transpose(0, 1)
            next_values = model.value(ro["next"].transpose(0, 1).reshape(K, T * N, -1)).view(K, T, N).transpose(0, 1)
            dones = ro["term"] | ro["trunc"]
            if episodic:
                rew = ro["rew"] + cfg.gamma * next_values * ro["trunc"] if cfg.bootstrap_truncated else ro["rew"]
                adv = discounted_returns(rew, dones, cfg.gamma) - values
            else:
                adv = gae(ro["rew"], values, next_values, ro["term"], dones, cfg.gamma, cfg.gae_lambda)
        flat = {  # [K, T*N, ...]: each seed's batch
            "obs": ro["obs"].transpose(0, 1).reshape(K, T * N, -1),
            "actions": ro["act"].transpose(0, 1).reshape(K, T * N, *act_shape),
            "logp": ro["logp"].transpose(0, 1).reshape(K, T * N),
            "adv": adv.transpose(0, 1).reshape(K, T * N),
            "values": values.transpose(0, 1).reshape(K, T * N),
        }
        flat["returns"] = flat["adv"] + flat["values"]
        if episodic:
            mask = ro["valid"].transpose(0, 1).reshape(K, T * N)
            metrics = _reinforce_update(model, opt, params, flat, mask, cfg)
        else:
            metrics = _update(model, opt, params, flat, cfg, progress)
        steps += T * N
        updates += 1
        elapsed = time.perf_counter() - start
        var_y = flat["returns"].var(1, unbiased=False)
        ev = (1 - (flat["returns"] - flat["values"]).var(1, unbiased=False) / var_y).tolist()
        metric_lists = {m: v.tolist() for m, v in metrics.items()}
        for k in range(K):
            logs[k].write(pending[k])
            avg = float(np.mean(recents[k][-100:])) if len(recents[k]) >= 100 else float("nan")
            up_logs[k].write([{"update": updates, "step": steps, "episode": episodes[k], "time": round(elapsed, 4),
                               "train/steps_per_second": round(steps / max(elapsed, 1e-9), 1), "rollout/avg100": avg,
                               **{m: v[k] for m, v in metric_lists.items()}, "value/explained_variance": ev[k]}])
        done_avgs = [float(np.mean(r[-100:])) for r in recents if len(r) >= 100]
        bar.update(steps, cfg.total_steps, list(episodes), float(np.mean(done_avgs)) if done_avgs else None,
                   steps * K / max(elapsed, 1e-9))
    seconds = time.perf_counter() - start
    bar.close()
    for k, s in enumerate(seed_list):
        logs[k].close()
        up_logs[k].close()
        torch.manual_seed(s)
        single = build_policy(replace(cfg, seed=s), env.obs_dim, env.action)
        save_model(run_dir / f"seed_{s}", model.export(k, single).cpu(), replace(cfg, seed=s), env, dev)
    finals = [float(np.mean(r[-100:])) if len(r) >= 100 else None for r in recents]
    return MultiSeedResult(run_dir, seed_list, finals, seconds, steps)


def _update(model: BatchedActorCritic, opt: torch.optim.Optimizer, params: list[nn.Parameter],
            flat: dict[str, torch.Tensor], cfg: Any, progress: float) -> dict[str, torch.Tensor]:
    K, B = flat["adv"].shape
    lr = cfg.lr * (1 - progress) if getattr(cfg, "anneal_lr", False) else cfg.lr
    for g in opt.param_groups:
        g["lr"] = lr
    if cfg.algo == "ppo":
        clip = cfg.clip_range * (1 - progress) if cfg.anneal_clip else cfg.clip_range
        epochs, mb = cfg.epochs, cfg.minibatch_size
    else:
        clip, epochs, mb = 0.0, 1, B
    sums: dict[str, torch.Tensor] = {}
    n = 0
    for _ in range(epochs):
        # A shuffle per seed; a single minibatch holding the whole batch needs none (its mean is the same).
        perm = torch.argsort(torch.rand(K, B, device=flat["adv"].device), dim=1) if mb < B else None
        for start in range(0, B, mb):
            if perm is None:
                batch = flat
            else:
                idx = perm[:, start:start + mb]
                batch = {k: torch.gather(v, 1, idx.view(K, -1, *([1] * (v.ndim - 2))).expand(-1, -1, *v.shape[2:]))
                         for k, v in flat.items()}
            loss, m = _losses(model, batch, cfg, clip)
            opt.zero_grad(set_to_none=True)
            loss.sum().backward()  # a sum over seeds: each seed's parameters get only its own gradient
            m["grad/norm"] = _per_seed_clip(params, cfg.max_grad_norm).detach()
            opt.step()
            for key, v in m.items():
                sums[key] = sums.get(key, 0) + v
            n += 1
    return {k: v / n for k, v in sums.items()}


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[K] means over each seed's valid steps."""
    return (x * mask).sum(1) / mask.sum(1).clamp(min=1)


def _reinforce_update(model: BatchedActorCritic, opt: torch.optim.Optimizer, params: list[nn.Parameter],
                      flat: dict[str, torch.Tensor], mask: torch.Tensor, cfg: Any) -> dict[str, torch.Tensor]:
    """One REINFORCE step per seed on its complete episodes (``mask``: steps of each env's first one)."""
    m = mask.float()
    adv = flat["adv"]
    if cfg.normalize == "advantages":
        mean = _masked_mean(adv, m)[:, None]
        std = torch.sqrt(_masked_mean((adv - mean) ** 2, m) * m.sum(1) / (m.sum(1) - 1).clamp(min=1))[:, None]
        adv = (adv - mean) / (std + 1e-8)
    logp, entropy = model.log_prob_entropy(flat["obs"], flat["actions"])
    pg = -_masked_mean(logp * adv.detach(), m)
    ent = _masked_mean(entropy, m)
    loss = pg - cfg.ent_coef * ent
    out = {"loss/policy": pg.detach(), "policy/entropy": ent.detach()}
    if model.critic is not None:
        vf = _masked_mean((model.value(flat["obs"]) - flat["returns"]) ** 2, m)
        loss = loss + cfg.vf_coef * vf
        out["loss/value"] = vf.detach()
    opt.zero_grad(set_to_none=True)
    loss.sum().backward()
    out["grad/norm"] = _per_seed_clip(params, cfg.max_grad_norm).detach()
    opt.step()
    out["loss/total"] = loss.detach()
    return out

"""How good is the policy-gradient estimate? Variance, signal-to-noise and bias, per estimator.

For a policy, draw K independent batches of E complete episodes. For every episode i and every
estimator, the per-episode gradient estimate is

    g_i = sum_t w_t * grad log pi(a_t | s_t)

with the estimator's weights w_t:

==================  ==============================================================
``full_return``      G_0, the whole episode's discounted return, at every step
``reward_to_go``     G_t, the discounted return from step t on
``baseline``         G_t - V(s_t), the learned critic as baseline
``gae_<lambda>``     GAE(lambda) advantages from the critic
``... +norm``        the same weights standardised over the batch (as training does)
==================  ==============================================================

Reported per estimator: the total variance (trace of the covariance) of g_i per episode and of
the batch mean; the signal-to-noise ratio ||mean|| / sqrt(trace Cov[batch mean]); the mean
cosine of each batch estimate with a reference gradient (reward-to-go over all K*E episodes);
and, where the env is a tabular MDP, the bias against the exact gradient computed by dynamic
programming. With gamma = 1 and a finite horizon the reward-to-go, baseline and full-return
estimators are unbiased; GAE with lambda < 1 is biased unless the critic is exact.

The global torch RNG is saved and restored around a diagnosis, so ``--diagnose-every`` leaves
the training run's numbers exactly as they would be without it.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ascent.envs import make_env
from ascent.envs.toy import TabularMDP, exact_objective
from ascent.policy import ActorCritic
from ascent.returns import discounted_returns, gae
from ascent.rollout import Collector, add_values

__all__ = ["diagnose", "EstimatorStats", "write_csv", "plot_diagnostics", "COLUMNS"]

COLUMNS = ["step", "estimator", "var_per_episode", "var_per_batch", "snr", "cosine_to_reference", "bias", "bias_z"]


@dataclass
class EstimatorStats:
    estimator: str
    var_per_episode: float
    var_per_batch: float
    snr: float
    cosine_to_reference: float
    bias: float = float("nan")  # ||mean - exact|| / ||exact|| (tabular MDPs only)
    bias_z: float = float("nan")  # ||mean - exact|| / its standard error

    def row(self, step: int) -> dict[str, Any]:
        return {"step": step, **{k: getattr(self, k) for k in COLUMNS[1:]}}


def _weights(rollout: Any, gamma: float, lams: Sequence[float], has_critic: bool) -> dict[str, torch.Tensor]:
    """[T, N] weights of every estimator (steps outside each env's first episode are masked later)."""
    rewards, dones = rollout.rewards, rollout.dones
    rtg = discounted_returns(rewards, dones, gamma)
    out = {"full_return": rtg[0:1].expand_as(rtg).clone(), "reward_to_go": rtg}
    if has_critic:
        out["baseline"] = rtg - rollout.values
        for lam in lams:
            out[f"gae_{lam:g}"] = gae(rewards, rollout.values, rollout.next_values, rollout.terminated, dones,
                                      gamma, lam)
    return out


def _episode_gradients(policy: ActorCritic, rollout: Any, weights: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Per-episode gradient estimates [N, P] for every estimator (and its +norm variant)."""
    params = policy.actor_parameters()
    valid = rollout.valid
    names = list(weights)
    w = {k: v.masked_fill(~valid, 0.0) for k, v in weights.items()}
    for k in names:
        sel = w[k][valid]
        std = sel.std() if sel.numel() > 1 else torch.tensor(1.0)
        w[f"{k}+norm"] = ((w[k] - sel.mean()) / (std + 1e-8)).masked_fill(~valid, 0.0)
    keys = list(w)
    grads: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
    T, N = valid.shape
    for i in range(N):
        steps = valid[:, i]
        obs, act = rollout.obs[steps, i], rollout.actions[steps, i]
        log_probs = policy.dist(obs).log_prob(act)
        stacked = torch.stack([w[k][steps, i] for k in keys])  # [n_estimators, T_i]
        g = torch.autograd.grad(log_probs, params, grad_outputs=stacked, is_grads_batched=True)
        flat = torch.cat([x.reshape(len(keys), -1) for x in g], 1)
        for j, k in enumerate(keys):
            grads[k].append(flat[j])
    return {k: torch.stack(v).double() for k, v in grads.items()}


def exact_gradient(policy: ActorCritic, mdp: TabularMDP) -> torch.Tensor:
    """grad J by dynamic programming through the policy's action probabilities (gamma = 1)."""
    obs = torch.eye(policy.obs_dim)
    probs = torch.softmax(policy.actor_output(policy.obs_norm.normalize(obs)), -1).double()  # the Categorical's probs
    J = exact_objective(mdp, probs)
    return torch.cat([g.reshape(-1) for g in torch.autograd.grad(J, policy.actor_parameters())]).double()


def diagnose(
    policy: ActorCritic,
    env_id: str,
    *,
    batches: int = 20,
    episodes: int = 8,
    gamma: float = 0.99,
    lams: Sequence[float] = (0.9, 0.95, 0.99),
    seed: int = 12345,
    env_kwargs: dict | None = None,
    frame_stack: int = 0,
) -> list[EstimatorStats]:
    """Statistics of every estimator's gradient for ``policy`` on fresh episodes of ``env_id``
    (made with ``env_kwargs`` and ``frame_stack`` as the policy was trained)."""
    rng_state = torch.get_rng_state()
    norm_state = {k: v.clone() for k, v in policy.obs_norm.state_dict().items()}
    torch.manual_seed(seed)
    env = make_env(env_id, episodes, env_kwargs=env_kwargs, action_masks=policy.action.masked, frame_stack=frame_stack)
    try:
        collector = Collector(env, policy, seed=seed, gamma=gamma)
        per_batch: dict[str, list[torch.Tensor]] = {}
        for _ in range(batches):
            ro = add_values(policy, collector.collect_episodes())
            grads = _episode_gradients(policy, ro, _weights(ro, gamma, lams, policy.has_critic))
            for k, g in grads.items():
                per_batch.setdefault(k, []).append(g)
    finally:
        env.close()
        torch.set_rng_state(rng_state)
        policy.obs_norm.load_state_dict(norm_state)  # collection updated it; training must not see that
    unwrapped = gym.make(env_id).unwrapped
    exact = exact_gradient(policy, unwrapped) if isinstance(unwrapped, TabularMDP) and gamma == 1.0 else None
    reference = torch.cat(per_batch["reward_to_go"]).mean(0)
    stats = []
    for k, gs in per_batch.items():
        episodes_all = torch.cat(gs)  # [K*E, P]
        means = torch.stack([g.mean(0) for g in gs])  # [K, P]
        mean = episodes_all.mean(0)
        var_ep = float(episodes_all.var(0).sum())
        var_batch = float(means.var(0).sum())
        cos = torch.nn.functional.cosine_similarity(means, reference[None], dim=1)
        s = EstimatorStats(k, var_ep, var_batch, float(mean.norm() / max(np.sqrt(var_batch), 1e-30)), float(cos.mean()))
        if exact is not None:
            err = mean - exact
            se = np.sqrt(var_ep / episodes_all.shape[0])
            s.bias = float(err.norm() / exact.norm())
            s.bias_z = float(err.norm() / max(se, 1e-30))
        stats.append(s)
    return stats


def format_table(stats: Sequence[EstimatorStats]) -> str:
    head = (f"{'estimator':<22}{'var/episode':>14}{'var/batch':>14}{'SNR':>9}{'cos(ref)':>10}"
            f"{'bias':>9}{'bias z':>9}")
    lines = [head, "-" * len(head)]
    for s in stats:
        bias = "" if np.isnan(s.bias) else f"{s.bias:9.3f}{s.bias_z:9.2f}"
        lines.append(f"{s.estimator:<22}{s.var_per_episode:14.4g}{s.var_per_batch:14.4g}{s.snr:9.3f}"
                     f"{s.cosine_to_reference:10.3f}{bias}")
    return "\n".join(lines)


def write_csv(path: Path, step: int, stats: Sequence[EstimatorStats]) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, COLUMNS)
        if new:
            w.writeheader()
        for s in stats:
            w.writerow(s.row(step))


def plot_diagnostics(csv_path: Path, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(csv_path)))
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    names = sorted({r["estimator"] for r in rows if "+norm" not in r["estimator"]})
    for name in names:
        rs = [r for r in rows if r["estimator"] == name]
        x = [int(r["step"]) for r in rs]
        for ax, key in zip(axes, ("var_per_batch", "snr", "cosine_to_reference")):
            ax.plot(x, [float(r[key]) for r in rs], marker="o", label=name)
    axes[0].set_yscale("log")
    for ax, title in zip(axes, ("gradient variance per batch (trace)", "signal-to-noise ratio",
                                "cosine to reference gradient")):
        ax.set(title=title, xlabel="env steps")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def run_diagnosis(run_dir: Path, *, step: int, batches: int, episodes: int, out_dir: Path | None = None,
                  seed: int = 12345) -> list[EstimatorStats]:
    """Diagnose a saved run's policy; append to ``diagnostics.csv`` and redraw ``diagnostics.png``."""
    from ascent.agent import load

    agent = load(run_dir)
    out_dir = Path(out_dir or run_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stats = diagnose(agent.policy, agent.env_id, batches=batches, episodes=episodes, gamma=agent.config.gamma,
                     lams=[lam for lam in (0.9, 0.95, 0.99)], seed=seed, env_kwargs=agent.config.env_kwargs,
                     frame_stack=agent.config.frame_stack)
    write_csv(out_dir / "diagnostics.csv", step, stats)
    plot_diagnostics(out_dir / "diagnostics.csv", out_dir / "diagnostics.png")
    return stats

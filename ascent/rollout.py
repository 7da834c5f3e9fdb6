"""Collecting experience: ``Collector.collect()`` steps a batched env under the current policy.

Rollout tensors are time-major:

=================  =================  ==============================================
field              shape              meaning
=================  =================  ==============================================
``obs``            [T, N, obs_dim]    normalised observation acted on at step t
``actions``        [T, N, *act]       sampled action (unclipped)
``log_probs``      [T, N]             log pi(a_t | s_t) at collection time
``rewards``        [T, N]             reward after step t (scaled if configured)
``terminated``     [T, N]             step t reached a terminal state
``truncated``      [T, N]             step t hit a time limit
``values``         [T, N]             V(s_t) (zeros without a critic)
``next_values``    [T, N]             V of the observation that followed step t
``valid``          [T, N]             step belongs to the batch (episode rollouts
                                      keep each env's first complete episode only)
=================  =================  ==============================================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ascent import kernels
from ascent.envs import BatchedEnv
from ascent.envs.wrappers import EpisodeTracker, RewardScaler
from ascent.errors import AscentError
from ascent.networks import RunningNorm
from ascent.policy import ActorCritic

# an episode longer than this is taken for one that never ends (Atari's longest, 108,000 frames at
# frame skip 4, is 27,000 steps)
LONGEST_EPISODE = 100_000

__all__ = ["Rollout", "Collector", "add_values", "value_observations", "return_moments_tensors",
           "load_return_moments", "LONGEST_EPISODE", "endless_episode"]


def endless_episode(steps: int, waiting: str) -> AscentError:
    """The error for an episode that has run ``steps`` (``LONGEST_EPISODE``) without ending, where
    ``waiting`` (training on complete episodes, an evaluation) waits for it to end."""
    return AscentError(
        f"an episode ran {steps:,} steps without ending; {waiting} waits for each to end, so an env that never "
        "ends stalls it: give the env a time limit (--env-kwargs max_episode_steps=N for a registered id; "
        "gymnasium.wrappers.TimeLimit around a factory's env)")


def return_moments_tensors(norm: RunningNorm) -> dict[str, torch.Tensor]:
    """The reward scaler's return moments as a checkpoint names them, whichever collector (local
    or Ray) saved them, so that a checkpoint resumes on either backend."""
    return {f"scaler.{k}": v.clone() for k, v in norm.state_dict().items()}


def load_return_moments(norm: RunningNorm, tensors: dict[str, torch.Tensor]) -> None:
    """``return_moments_tensors``' inverse."""
    norm.load_state_dict({k[len("scaler."):]: v for k, v in tensors.items() if k.startswith("scaler.")})


@dataclass
class Rollout:
    obs: torch.Tensor
    actions: torch.Tensor
    log_probs: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    next_obs: torch.Tensor
    valid: torch.Tensor
    values: torch.Tensor | None = None
    next_values: torch.Tensor | None = None
    # V(obs[t]) from the collector's own pass through a shared encoder, at the collection's
    # parameters (add_values takes them instead of encoding the frames again)
    collected_values: torch.Tensor | None = None
    episodes: list[tuple[float, int]] = field(default_factory=list)  # (return, length), in finish order
    complete: bool = False  # every step is valid (a fixed-length rollout): no mask to read

    @property
    def dones(self) -> torch.Tensor:
        return self.terminated | self.truncated

    @property
    def num_steps(self) -> int:
        """Env steps that entered the batch."""
        return self.valid.numel() if self.complete else int(self.valid.sum())


class Collector:
    """Owns the env's current observation, episode statistics and reward scaler between calls."""

    def __init__(
        self,
        env: BatchedEnv,
        policy: ActorCritic,
        *,
        seed: int,
        gamma: float,
        scale_rewards: bool = False,
        device: torch.device | str = "cpu",
    ) -> None:
        self.env = env
        self.policy = policy
        self.device = torch.device(device)
        self.tracker = EpisodeTracker(env.num_envs, self.device)
        self.scaler = RewardScaler(env.num_envs, gamma, self.device) if scale_rewards else None
        self._seed: int | None = seed
        self._obs: torch.Tensor | None = None  # normalised observation to act on next

    def _reset(self) -> torch.Tensor:
        raw = self.env.reset(seed=self._seed)
        self._seed = None  # seed once; later resets continue the env's own RNG stream
        self.tracker.clear()
        self.policy.obs_norm.update(raw)
        return self.policy.obs_norm.normalize(raw)

    @torch.no_grad()
    def collect(self, num_steps: int) -> Rollout:
        """``num_steps`` steps of every env, continuing the episodes in progress."""
        if self._obs is None:
            self._obs = self._reset()
        if self._writes_arrays():
            rollout = self._run_arrays(num_steps)
            if rollout is not None:
                return rollout
        return self._run(num_steps, until_done=False)

    @torch.no_grad()
    def collect_episodes(self) -> Rollout:
        """One complete episode from every env, all started afresh for this batch."""
        self._obs = self._reset()
        return self._run(None, until_done=True)

    def _run(self, num_steps: int | None, until_done: bool) -> Rollout:
        env, policy, n = self.env, self.policy, self.env.num_envs
        norm = policy.obs_norm
        cols: tuple[list[torch.Tensor], ...] = tuple([] for _ in range(9))  # one list per Rollout field
        obs_, act_, logp_, rew_, term_, trunc_, next_, valid_, value_ = cols
        shared = policy.shares_encoder  # one encoder pass gives the critic's values too
        episodes: list[tuple[float, int]] = []
        open_ = torch.ones(n, dtype=torch.bool, device=self.device)  # for episode mode: first episode running
        obs = self._obs
        assert obs is not None
        t = 0
        while True:
            if shared:
                action, log_prob, value = policy.sample_and_value(obs)
                value_.append(value)
            else:
                action, log_prob = policy.sample(obs)
            step = env.step(action)
            done = step.terminated | step.truncated
            if norm.enabled:
                norm.update(step.obs)
                next_obs = norm.normalize(step.next_obs)
                new_obs = norm.normalize(step.obs)
            else:
                next_obs, new_obs = step.next_obs, step.obs
            reward = self.scaler(step.reward, done) if self.scaler is not None else step.reward
            obs_.append(obs)
            act_.append(action)
            logp_.append(log_prob)
            rew_.append(reward)
            term_.append(step.terminated)
            trunc_.append(step.truncated)
            next_.append(next_obs)
            valid_.append(open_.clone() if until_done else open_)
            finished = self.tracker.step(step.reward, done)
            if step.games is not None and not until_done:
                finished = step.games  # games, not the learner's episodes (Atari's lives)
            if until_done:
                # Episodes after an env's first one are not part of this batch.
                kept = done & open_
                if finished:
                    idx = torch.nonzero(done).squeeze(-1).tolist()
                    episodes.extend(e for i, e in zip(idx, finished) if bool(kept[i]))
                open_ = open_ & ~done
            elif finished:
                episodes.extend(finished)
            obs = new_obs
            t += 1
            if until_done and not bool(open_.any()):
                break
            if until_done and t >= LONGEST_EPISODE:
                raise endless_episode(t, "training on complete episodes")
            if not until_done and t >= num_steps:  # type: ignore[operator]
                break
        self._obs = obs
        return Rollout(
            obs=torch.stack(obs_),
            actions=torch.stack(act_),
            log_probs=torch.stack(logp_),
            rewards=torch.stack(rew_),
            terminated=torch.stack(term_),
            truncated=torch.stack(trunc_),
            next_obs=torch.stack(next_),
            valid=torch.stack(valid_),
            collected_values=torch.stack(value_) if shared else None,
            episodes=episodes,
            complete=not until_done,
        )

    def _writes_arrays(self) -> bool:
        """Whether a fixed-length rollout can be kept in NumPy buffers end to end: an env with
        ``step_into`` (Gymnasium's sync vector env) on the CPU."""
        return getattr(self.env, "writes_arrays", False) and self.device.type == "cpu"

    def _run_arrays(self, num_steps: int) -> Rollout | None:
        """``_run(num_steps)``, value for value, with the policy's compiled sampler and the env
        writing straight into time-major NumPy buffers: no tensor is made or stacked per step,
        which is most of what a step costs besides the env itself for a small network on a few
        Python envs. None (before any step) where the compiled sampler does not apply."""
        env, n, steps = self.env, self.env.num_envs, num_steps
        assert self._obs is not None
        obs = np.empty((steps + 1, n, self.env.obs_dim), dtype=np.float32)  # obs[t + 1]: what step t led to
        spec = self.policy.action
        actions = (np.empty((steps, n, spec.param_dim), dtype=np.float32) if spec.kind in ("box", "multi_binary")
                   else np.empty((steps, n, len(spec.nvec)), dtype=np.int64) if spec.kind == "multi_discrete"
                   else np.empty((steps, n), dtype=np.int64))
        log_probs = np.empty((steps, n), dtype=np.float32)
        sample = self.policy.rollout_sampler(obs, actions, log_probs)
        if sample is None:
            return None
        next_obs = np.empty((steps, n, self.env.obs_dim), dtype=np.float32)
        rewards = np.empty((steps, n), dtype=np.float32)
        terminated = np.empty((steps, n), dtype=bool)
        truncated = np.empty((steps, n), dtype=bool)
        obs[0] = self._obs.numpy()
        step_into, check_rows = env.step_into, env.check_rows  # type: ignore[attr-defined]
        norm, scaler = self.policy.obs_norm, self.scaler
        # between the env and the policy: the env writes raw rows here, and the step's own
        # normalising and reward scaling (the per-step path's tensor ops, on views) fill the rollout
        raw_obs = np.empty((n, self.env.obs_dim), dtype=np.float32) if norm.enabled else None
        raw_next = np.empty((steps, n, self.env.obs_dim), dtype=np.float32) if norm.enabled else next_obs
        raw_rewards = np.empty((steps, n), dtype=np.float32) if scaler is not None else rewards
        # the same normalising and scaling in one compiled call each, where NumPy's cost per call
        # on a few rows is most of a MuJoCo step (None: the code below)
        norm_step = scale_step = None
        if raw_obs is not None and (moments := norm.numpy_moments()) is not None:
            norm_step = kernels.obs_norm_stepper(moments, norm.clip, raw_obs, raw_next, obs, next_obs,
                                                 passthrough=norm.passthrough)
        if scaler is not None and (state := scaler.numpy_state()) is not None:
            scale_step = kernels.reward_scale_stepper(state[0], state[1], scaler.gamma, scaler.clip, raw_rewards,
                                                      terminated, truncated, rewards)
        t = 0
        try:
            for t in range(steps):
                sample(t)
                step_into(actions[t], obs[t + 1] if raw_obs is None else raw_obs, raw_next[t], raw_rewards[t],
                          terminated[t], truncated[t], check=False)
                if norm_step is not None:
                    norm_step(t)
                elif raw_obs is not None:
                    new = torch.from_numpy(raw_obs)
                    norm.update(new)
                    obs[t + 1] = norm.normalize(new).numpy()
                    next_obs[t] = norm.normalize(torch.from_numpy(raw_next[t])).numpy()
                if scale_step is not None:
                    scale_step(t)
                elif scaler is not None:
                    done = torch.from_numpy(terminated[t] | truncated[t])
                    rewards[t] = scaler(torch.from_numpy(raw_rewards[t]), done).numpy()
        except Exception:
            # an env that fails after returning a non-finite value: that value is the error to name
            check_rows(raw_next[:t], raw_rewards[:t])
            raise
        check_rows(raw_next, raw_rewards)
        episodes = self.tracker.step_rows(raw_rewards, terminated | truncated)
        if getattr(env, "reports_games", False):
            episodes = env.pop_games()  # type: ignore[attr-defined]  # games, not lives
        self._obs = torch.from_numpy(obs[steps].copy())
        return Rollout(
            obs=torch.from_numpy(obs[:steps]),
            actions=torch.from_numpy(actions),
            log_probs=torch.from_numpy(log_probs),
            rewards=torch.from_numpy(rewards),
            terminated=torch.from_numpy(terminated),
            truncated=torch.from_numpy(truncated),
            next_obs=torch.from_numpy(next_obs),
            valid=torch.ones(steps, n, dtype=torch.bool),
            episodes=episodes,
            complete=True,
        )

    def stats(self) -> dict[str, float]:
        """Collector diagnostics for updates.csv (none for the local one)."""
        return {}

    # --- resume --------------------------------------------------------------------------------
    def state(self) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
        """What resuming needs to continue collection exactly: (JSON-able fields, named tensors)."""
        meta: dict[str, Any] = {"tracker": self.tracker.state(), "seed": self._seed}
        tensors: dict[str, torch.Tensor] = {}
        if self._obs is not None:
            tensors["collector.obs"] = self._obs
        if self.scaler is not None:
            meta["scaler_ret"] = self.scaler.ret.tolist()
            tensors.update(return_moments_tensors(self.scaler.norm))
        return meta, tensors

    def load(self, meta: dict[str, Any], tensors: dict[str, torch.Tensor]) -> None:
        """Continue from ``state()``'s output; without ``collector.obs``, from a fresh reset."""
        self.tracker.load(meta["tracker"])
        self._seed = meta["seed"]
        if self.scaler is not None:
            if "scaler_ret" in meta:
                self.scaler.ret.copy_(torch.tensor(meta["scaler_ret"], dtype=torch.float64))
            load_return_moments(self.scaler.norm, tensors)
        obs = tensors.get("collector.obs")
        self._obs = None if obs is None else obs.to(self.device)


def value_observations(rollout: Rollout) -> tuple[torch.Tensor, torch.Tensor]:
    """Every observation whose value an estimate needs, as one ``[T N + N + F, obs_dim]`` batch:
    each step's (time-major), the N after the last step, then the true final observation of each
    of the F episodes that ended, in (t, i) order (after an episode end, obs[t + 1] is a reset
    observation); and the rollout's dones, which place those F rows."""
    T, N = rollout.rewards.shape
    every = torch.cat([rollout.obs.reshape(T * N, -1), bootstrap_observations(rollout)])
    return every, rollout.dones


def bootstrap_observations(rollout: Rollout) -> torch.Tensor:
    """The observations an estimate bootstraps from, as ``value_observations`` places them after
    the steps': the N after the last step, then each ended episode's true final one."""
    return torch.cat([rollout.next_obs[-1], rollout.next_obs[rollout.dones]])


@torch.no_grad()
def add_values(policy: ActorCritic, rollout: Rollout) -> Rollout:
    """Fill ``values`` and ``next_values`` with one batched critic pass (zeros without a critic).
    Where the collector's pass through a shared encoder already gave V(obs[t]), only the
    bootstrapping states (the last next observation, and each ended episode's) are evaluated."""
    T, N = rollout.rewards.shape
    if not policy.has_critic:
        rollout.values = torch.zeros(T, N, device=rollout.rewards.device)
        rollout.next_values = torch.zeros(T, N, device=rollout.rewards.device)
        return rollout
    if rollout.collected_values is not None:  # the collector's pass gave V(obs[t]): only the bootstraps are left
        values = rollout.collected_values
        v = torch.cat([values.reshape(T * N), policy.value(bootstrap_observations(rollout))])
    else:
        v = policy.value(value_observations(rollout)[0])
        values = v[:T * N].reshape(T, N)
    dones = rollout.dones
    next_values = torch.cat([values[1:], v[T * N:T * N + N][None]], 0)
    if v.shape[0] > T * N + N:  # some episode ended
        next_values[dones] = v[T * N + N:]
    rollout.values, rollout.next_values = values, next_values
    return rollout

"""Ray rollout workers behind the local collector's interface.

Each worker is a Ray actor holding its own batched env and a copy of the policy, running the
ordinary ``ascent.rollout.Collector``. Every iteration the learner puts the current weights in
Ray's object store once (one object, fetched by every worker), each worker collects its share of
the envs for the same number of steps, and the learner concatenates the returned arrays along
the env axis into one ``Rollout``. No algorithm code knows which backend produced it.

Running statistics (``normalize_obs``'s observation moments, ``scale_rewards``' return moments)
are the learner's, as RLlib's filters are the driver's: each worker starts a collection from the
moments the learner broadcast, normalises with them as they update over its own steps, and sends
back only what its steps added (``moments_added``). The learner merges every worker's share in
worker order, so after each iteration its moments are those of every observation (every return)
collected, as on one machine. Each env's running discounted return stays with its worker, like
the env itself.

Resume: a checkpoint holds every worker's envs, observation, episodes in progress and sampling
RNG (``state``), and ``load`` writes them back into the new run's workers, so a resumed run goes
on as the uninterrupted one did, wherever the envs can be copied.

Faults: workers are created with unlimited restarts. When one dies mid-collection, Ray restarts
its process (a fresh env, its episodes in progress lost); the collector logs the event and asks
the restarted worker for its share again, so the batch keeps its shape and the run goes on.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any

import numpy as np
import torch

from ascent.errors import AscentError
from ascent.networks import RunningNorm, moments_added
from ascent.rollout import Rollout, load_return_moments, return_moments_tensors
from ascent.seeds import derive_seed

__all__ = ["RayCollector", "import_ray", "init_ray"]

_FIELDS = ("obs", "actions", "log_probs", "rewards", "terminated", "truncated", "next_obs", "valid")


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise AscentError("the Ray backend needs Ray: pip install 'ascent[ray]'") from None
    return ray


def init_ray(address: str = "", num_cpus: int | None = None) -> Any:
    """Ray, connected: to the cluster at ``address`` ('auto' or HOST:PORT), or to a local one
    started here with ``num_cpus`` CPUs (None: the machine's). Already connected: as it is.

    Ray runs its worker processes at nice 15 (its ``worker_niceness``), to yield to the driver.
    ascent's rollout workers and trials are the work the driver waits on, and at nice 15 anything
    else running at normal priority starves them (a Ray actor took 55 s to import torch beside two
    ordinary training processes on a 2-core machine, against 2 s): a local cluster started here
    runs them at normal priority, unless ``RAY_worker_niceness`` is set. A joined cluster keeps
    its own setting."""
    ray = import_ray()
    if ray.is_initialized():
        return ray
    if address:
        ray.init(address=address, log_to_driver=False)
        return ray
    unset = "RAY_worker_niceness" not in os.environ
    if unset:
        os.environ["RAY_worker_niceness"] = "0"  # read by the raylet this starts, and its workers
    try:
        ray.init(num_cpus=num_cpus, log_to_driver=False, include_dashboard=False)
    finally:
        if unset:
            del os.environ["RAY_worker_niceness"]
    return ray


class _Worker:
    """The body of a Ray actor: an env, a policy and a local Collector."""

    def __init__(self, cfg_values: dict, algo: str, num_envs: int, seed: int) -> None:
        torch.set_num_threads(1)
        from ascent.build import build_policy
        from ascent.config import make_config
        from ascent.envs import make_env
        from ascent.rollout import Collector

        # The full run's config (its num_envs included, so it validates); this worker steps its share.
        cfg = make_config(algo, cfg_values["env_id"], {k: v for k, v in cfg_values.items()
                                                       if k not in ("algo", "env_id")}, preset=None)
        torch.manual_seed(seed)
        self.seed = seed
        self.env = make_env(cfg.env_id, num_envs, backend=cfg.env_backend, vector_mode="sync",
                            env_kwargs=cfg.env_kwargs, action_masks=cfg.action_masks, frame_stack=cfg.frame_stack)
        self.policy = build_policy(cfg, self.env.obs_dim, self.env.action, self.env.image)
        self.collector = Collector(self.env, self.policy, seed=seed, gamma=cfg.gamma,
                                   scale_rewards=cfg.scale_rewards)

    def pid(self) -> int:
        return os.getpid()

    def collect(self, weights: dict[str, torch.Tensor], num_steps: int | None,
                return_moments: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                fresh_seed: int | None = None) -> dict[str, Any]:
        if fresh_seed is not None:
            self._start_fresh(fresh_seed)
        self.policy.load_state_dict(weights)  # the observation moments with them
        obs_norm, scaler = self.policy.obs_norm, self.collector.scaler
        if scaler is not None and return_moments is not None:
            scaler.norm.set_moments(*return_moments)
        norms = {"obs_moments": obs_norm if obs_norm.enabled else None,
                 "return_moments": None if scaler is None else scaler.norm}
        before = {key: norm.moments() for key, norm in norms.items() if norm is not None}
        t = time.perf_counter()
        ro = self.collector.collect_episodes() if num_steps is None else self.collector.collect(num_steps)
        out = {f: getattr(ro, f).numpy() for f in _FIELDS}
        for key, norm in norms.items():  # what this collection's steps added to each
            out[key] = None if norm is None else moments_added(before[key], norm.moments())
        out["episodes"] = ro.episodes
        out["seconds"] = time.perf_counter() - t
        return out

    def _start_fresh(self, seed: int) -> None:
        """Fresh episodes from ``seed``, and a sampling stream of their own: a worker Ray
        restarted, or one resumed where its envs could not be copied, would otherwise replay the
        episodes its run began with."""
        torch.manual_seed(seed)
        self.seed = seed
        meta, tensors = self.collector.state()
        tensors.pop("collector.obs", None)  # no observation: the next collection resets from the seed
        self.collector.load({**meta, "seed": seed}, tensors)

    def state(self) -> dict[str, Any] | None:
        """What this worker needs to go on exactly where it stopped (its envs, its collector's
        observation, episode statistics and running returns, its sampling RNG), or None where
        its envs cannot be copied."""
        env_state = self.env.get_state()
        if env_state is None:
            return None
        meta, tensors = self.collector.state()
        return {"env": env_state, "collector": meta, "tensors": {**tensors, "rng": torch.get_rng_state()}}

    def load(self, env_state: dict[str, Any], meta: dict[str, Any], tensors: dict[str, torch.Tensor]) -> None:
        self.env.reset(seed=self.seed)  # the envs exist before their state is written into them
        self.env.set_state(env_state)
        self.collector.load(meta, tensors)
        torch.set_rng_state(tensors["rng"])


class RayCollector:
    """``collect(num_steps)`` / ``collect_episodes()`` over ``workers`` Ray actors."""

    def __init__(self, cfg: Any, policy: Any, *, workers: int, address: str = "", log: Any = None) -> None:
        if cfg.num_envs % workers:
            raise AscentError(f"num_envs={cfg.num_envs} does not split over {workers} workers; "
                              "pick num_envs a multiple of --workers")
        ray = self.ray = init_ray(address, num_cpus=max(os.cpu_count() or 1, workers))
        from ascent.config import to_dict

        values = to_dict(cfg)
        actor = ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=0)(_Worker)
        per = cfg.num_envs // workers
        self.workers = [actor.remote(values, cfg.algo, per, derive_seed(cfg.seed, "ray worker", i)) for i in range(workers)]
        self.policy = policy
        self.log = log or (lambda msg: print(msg, file=sys.stderr))
        self.restarts = 0
        self.restart_timeout = float(getattr(cfg, "ray_restart_timeout", 120.0))
        self.last_seconds: list[float] = []
        self.broadcast_seconds = 0.0
        self._seed: int | None = cfg.seed
        self._root_seed = cfg.seed
        # worker index -> the seed its next collection starts fresh episodes from
        self._fresh: dict[int, int] = {}
        # the learner's return moments for scale_rewards (the observation moments are the policy's)
        self.return_norm = RunningNorm(()) if cfg.scale_rewards else None

    def pids(self) -> list[int]:
        return self.ray.get([w.pid.remote() for w in self.workers])

    def _gather(self, num_steps: int | None) -> Rollout:
        t = time.perf_counter()
        weights = self.ray.put({k: v.detach().cpu() for k, v in self.policy.state_dict().items()})
        self.broadcast_seconds = time.perf_counter() - t
        return_moments = None if self.return_norm is None else self.return_norm.moments()
        pending = {i: w.collect.remote(weights, num_steps, return_moments, self._fresh.get(i))
                   for i, w in enumerate(self.workers)}
        results: dict[int, dict] = {}
        tries = dict.fromkeys(pending, 0)
        lost_since: dict[int, float] = {}  # when each failing worker first failed in this collection
        while pending:
            i, ref = next(iter(pending.items()))
            try:
                results[i] = self.ray.get(ref)
                del pending[i]
            except self.ray.exceptions.RayActorError as e:
                now = time.monotonic()
                if i not in lost_since:  # one death, however many calls fail while Ray restarts it
                    lost_since[i] = now
                    self.restarts += 1
                    self.log(f"ray: worker {i} died during collection; Ray restarts it and its share is collected "
                             f"again ({self.restarts} restart(s) so far)")
                    # the restarted worker's envs are new: episodes of their own, not the run's first ones again
                    self._fresh[i] = derive_seed(self._root_seed, "ray worker", i, "restart", self.restarts)
                elif now - lost_since[i] > self.restart_timeout:
                    cause = str(e).strip().splitlines()[-1][:300]
                    raise AscentError(f"ray worker {i} is lost: it did not come back within {self.restart_timeout:g} s "
                                      f"of restarting ({cause}); check the cluster, or raise ray_restart_timeout"
                                      ) from None
                # a restarting actor refuses calls for a while (longer on a busy machine): back off
                time.sleep(min(0.05 * 2 ** tries[i], 2.0))
                tries[i] += 1
                pending[i] = self.workers[i].collect.remote(weights, num_steps, return_moments, self._fresh.get(i))
        self._fresh.clear()
        parts = [results[i] for i in range(len(self.workers))]
        for p in parts:  # in worker order, so that a run's moments do not depend on which finished first
            if p["obs_moments"] is not None:
                self.policy.obs_norm.merge(*p["obs_moments"])
            if p["return_moments"] is not None and self.return_norm is not None:
                self.return_norm.merge(*p["return_moments"])
        self.last_seconds = [p["seconds"] for p in parts]
        if num_steps is None:  # complete episodes: pad every part to the longest
            T = max(p["obs"].shape[0] for p in parts)
            for p in parts:
                extra = T - p["obs"].shape[0]
                if extra:
                    for f in _FIELDS:
                        pad = np.zeros((extra, *p[f].shape[1:]), dtype=p[f].dtype)
                        p[f] = np.concatenate([p[f], pad])
        fields: dict[str, Any] = {f: torch.from_numpy(np.concatenate([p[f] for p in parts], axis=1)) for f in _FIELDS}
        episodes = [e for p in parts for e in p["episodes"]]
        # fixed-length parts: every step is valid
        return Rollout(**fields, episodes=episodes, complete=num_steps is not None)

    def collect(self, num_steps: int) -> Rollout:
        return self._gather(num_steps)

    def collect_episodes(self) -> Rollout:
        return self._gather(None)

    def stats(self) -> dict[str, float]:
        return {"ray/worker_restarts": float(self.restarts), "ray/collect_seconds_max": max(self.last_seconds),
                "ray/broadcast_seconds": self.broadcast_seconds}

    def state(self) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
        """The learner's running statistics (the observation moments are saved with the policy)
        and, under ``workers``, each worker's own state, so that a resume goes on with the
        episodes in progress. Where a worker's envs cannot be copied, there is no ``workers``
        and a resume starts fresh episodes."""
        tensors = {} if self.return_norm is None else return_moments_tensors(self.return_norm)
        meta: dict[str, Any] = {"tracker": {"returns": [], "lengths": []}, "seed": self._seed}
        states = self.ray.get([w.state.remote() for w in self.workers])
        if all(s is not None for s in states):
            meta["workers"] = [{"env": s["env"], "collector": s["collector"]} for s in states]
            for i, s in enumerate(states):
                tensors.update({f"ray.{i}.{k}": v for k, v in s["tensors"].items()})
        return meta, tensors

    def load(self, meta: dict[str, Any], tensors: dict[str, torch.Tensor]) -> None:
        self._seed = meta.get("seed")
        if self.return_norm is not None:
            load_return_moments(self.return_norm, tensors)
        saved = meta.get("workers")
        if saved is None:  # fresh episodes, from the resume's own seed
            if self._seed is not None:
                self._fresh = {i: derive_seed(self._seed, "ray worker", i) for i in range(len(self.workers))}
            return
        if len(saved) != len(self.workers):  # the config fixes the count; only an edited file differs
            raise AscentError(f"the checkpoint holds {len(saved)} Ray workers' state, this run has "
                              f"{len(self.workers)}; resume with workers = {len(saved)}")
        self.ray.get([w.load.remote(s["env"], s["collector"],
                                    {k[len(f"ray.{i}."):]: v for k, v in tensors.items() if k.startswith(f"ray.{i}.")})
                      for i, (w, s) in enumerate(zip(self.workers, saved))])

    def close(self) -> None:
        for w in self.workers:
            self.ray.kill(w)

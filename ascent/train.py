"""The one training loop: collect -> estimate -> update -> log -> checkpoint -> stop?"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import gymnasium as gym
import numpy as np
import torch

import ascent
from ascent import rundir
from ascent.accel import Gradient
from ascent.algos import ALGORITHMS
from ascent.build import build_policy, check_observations, resolve_device, versions
from ascent.checkpoint import (
    Counters,
    best_evaluation,
    read_counters,
    restore,
    save_checkpoint,
    save_model,
    tidy_after_kill,
)
from ascent.config import Config, budget_cap, check_sizes, fresh_config, load_preset, make_config, to_toml
from ascent.envs import make_env
from ascent.envs.gym_adapter import cpu_cores
from ascent.errors import AscentError
from ascent.files import atomic_write
from ascent.logging import counted, read_csv
from ascent.plots import CurvesDrawer
from ascent.policy import ActorCritic
from ascent.recording import Recorder
from ascent.rollout import Collector, add_values
from ascent.stopping import SignalStop, StopFlag, hand_on, signal_stop_reason, stopped_message, stopping_signal

__all__ = ["train", "RunResult", "UpdateEvent"]



@dataclass(frozen=True)
class UpdateEvent:
    """What ``train(on_update=...)`` receives after every update."""

    update: int
    steps: int
    episodes: int
    train_seconds: float
    avg100: float | None  # mean of the last 100 episode returns (None before 100 episodes)
    mean_return: float | None  # mean of the last (up to) 100 episode returns (None before any)
    metrics: dict[str, float]  # the update's row of updates.csv: losses, entropy, KL, ...
    run_dir: Path
    evaluation: float | None = None  # the mean return of the evaluation made after this update (eval_every), else None


@dataclass
class RunResult:
    """What a finished (or stopped) run knows about itself; the files in ``run_dir`` are the record."""

    run_dir: Path
    config: Config
    steps: int
    episodes: int
    updates: int
    train_seconds: float
    solved: bool
    stop_reason: str
    episode_returns: list[float] = field(repr=False, default_factory=list)

    @property
    def avg100(self) -> float | None:
        r = self.episode_returns[-100:]
        return float(np.mean(r)) if r else None

    def metrics(self) -> dict[str, list[float]]:
        """updates.csv as columns."""
        return read_csv(self.run_dir / "updates.csv")

    def load(self) -> Any:
        return ascent.load(self.run_dir)

    def plot(self) -> Any:
        """A matplotlib figure of this run's curves."""
        from ascent.plots import plot_runs

        return plot_runs([self.run_dir])

    def __str__(self) -> str:
        avg = "n/a" if self.avg100 is None else f"{self.avg100:.1f}"
        return (
            f"{self.config.algo} on {self.config.env_id} (seed {self.config.seed}): {self.stop_reason}; "
            f"{counted(self.steps, 'step')}, {counted(self.episodes, 'episode')}, {counted(self.updates, 'update')} in "
            f"{self.train_seconds:.1f} s ({self.steps / max(self.train_seconds, 1e-9):,.0f} steps/s); "
            f"100-episode average {avg}; run directory {self.run_dir}"
        )

    def _repr_html_(self) -> str:
        """A short summary table for Jupyter."""
        avg = "n/a" if self.avg100 is None else f"{self.avg100:.1f}"
        rows = [("algorithm", self.config.algo), ("env", self.config.env_id), ("seed", self.config.seed),
                ("result", self.stop_reason), ("env steps", f"{self.steps:,}"), ("episodes", f"{self.episodes:,}"),
                ("updates", f"{self.updates:,}"), ("training time", f"{self.train_seconds:.1f} s"),
                ("100-episode average", avg), ("run directory", str(self.run_dir))]
        body = "".join(f"<tr><th style='text-align:left'>{k}</th><td>{v}</td></tr>" for k, v in rows)
        return f"<table>{body}</table>"


def train(
    algo: str,
    env_id: str | None = None,
    *,
    seed: int | None = None,
    steps: int | None = None,
    episodes: int | None = None,
    target: float | str | None = "auto",
    out: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
    config: str | Path | None = None,
    preset: str | Path | None = "auto",
    device: str | None = None,
    force: bool = False,
    resume: str | Path | None = None,
    progress: bool = True,
    log_every: int = 1,
    stop_at_steps: int | None = None,
    seeds: int | list[int] | None = None,
    env: Any = None,
    env_kwargs: dict[str, Any] | None = None,
    on_update: Callable[[UpdateEvent], bool | None] | None = None,
    curves: bool = True,
    on_signal: str = "raise",
) -> Any:
    """Train ``algo`` on ``env_id`` and return the run's result; every file lands in the run directory.

    ``overrides`` are config fields (as ``--set key=value``); ``config`` is a TOML file of them (a
    run's own ``config.toml`` reruns it exactly); ``resume`` continues a run from its checkpoint.
    ``stop_at_steps`` pauses the run (checkpointed, resumable) once that many env steps are done,
    without touching schedules tied to ``total_steps``: for training in chunks.
    ``on_update(event)`` is called after every update with an ``UpdateEvent``; returning False
    stops the run there (checkpointed and resumable), for early stopping, custom logging or a live
    plot. ``curves=False`` skips drawing curves.png when the run ends (``ascent plot RUN`` draws it
    later), for callers that train many runs and draw one figure of them all, as ``seeds=K`` does.
    ``env`` may be an id, an ``EnvSpec`` or a factory (``lambda: gym.make(...)``);
    ``env_kwargs`` go to ``gym.make`` and are recorded in config.toml.
    ``target`` is the 100-episode average to stop at: "auto" (the env's registered threshold, if it
    has one), None (train to the budget) or a number.
    ``seeds=K`` (seeds 0 to K-1, or ``seed`` to ``seed``+K-1; or a list of seeds) trains one ordinary
    run per seed under ``out/seed_k``, in parallel worker processes (``ascent.multiseed.train_seeds``),
    and returns a ``MultiSeedResult``; with ``resume=OUT`` it continues every seed.
    A Ctrl-C (SIGINT) or SIGTERM finishes the current update and saves a checkpoint that
    ``resume`` continues. Then, with ``on_signal="raise"``, the signal goes on to the handler that
    was in place before the run, so it acts as it would have without ascent: Python's own raises
    KeyboardInterrupt, and SIGTERM's default ends the process. A script that trains runs one
    after another stops there. With ``on_signal="return"``, the result comes back with
    ``stop_reason`` "stopped by SIGINT" (or SIGTERM) instead. With ``seeds=K``, a signal stops
    every seed, each saved (``resume=OUT`` continues them all): seeds trained one after another
    in this process then hand it on as one run does, and seeds in worker processes return.
    """
    if on_signal not in ("raise", "return"):
        raise AscentError(f"on_signal={on_signal!r}: give 'raise' or 'return'")
    try:
        return _train(algo, env_id, seed, steps, episodes, target, out, overrides, config, preset, device, force,
                      resume, progress, log_every, stop_at_steps, seeds, env, env_kwargs, on_update, curves)
    except SignalStop as stop:
        stopped = stop  # handed on below, outside this except: its traceback is the signal's alone
    return hand_on(stopped) if on_signal == "raise" else stopped.result


def _train(algo: str, env_id: str | None, seed: int | None, steps: int | None, episodes: int | None,
           target: float | str | None, out: str | Path | None, overrides: dict[str, Any] | None,
           config: str | Path | None, preset: str | Path | None, device: str | None, force: bool,
           resume: str | Path | None, progress: bool, log_every: int, stop_at_steps: int | None,
           seeds: int | list[int] | None, env: Any, env_kwargs: dict[str, Any] | None,
           on_update: Callable[[UpdateEvent], bool | None] | None, curves: bool) -> Any:
    env_id, factory, note = _env_source(env_id if env is None else env, env_kwargs)
    if (envs := getattr(factory, "num_envs", None)) is not None and resume is None:
        # a vector env of the user's decides the number of envs, before the config is checked
        overrides = {"num_envs": envs, **(overrides or {})}
    if env_kwargs:
        overrides = {**(overrides or {}), "env_kwargs": dict(env_kwargs)}
    if resume is not None:  # a single run's or every seed's
        others = {"seed": seed, "target": None if target == "auto" else target, "overrides": overrides or None,
                  "env_kwargs": env_kwargs, "config": config, "device": device,
                  "force": force or None, "preset": None if preset == "auto" else preset}
        flags = {"overrides": "--set", "env_kwargs": "--env-kwargs"}  # each named as Python and the CLI call it
        given = [f"{k} ({flags.get(k, '--' + k)})" for k, v in others.items() if v is not None]
        if given:
            raise AscentError(f"--resume continues a run as it was configured; it takes --steps or --episodes "
                              f"(a new budget), not {', '.join(given)}; start a new run for other settings")
    if seeds is None and resume is not None and (seeded := rundir.seed_dirs(resume)) is not None:
        seeds = len(seeded)  # a multi-seed run resumes whole
    if seeds is not None:
        from ascent.multiseed import train_seeds

        if factory is not None:
            raise AscentError("seeds=K takes an env id; register a factory's env with gymnasium.register first")
        apart = [name for name, value in (("on_update", on_update), ("stop_at_steps", stop_at_steps)) if value is not None]
        if apart:
            raise AscentError(f"{', '.join(apart)}: not with seeds=K, whose seeds train in processes of their own; "
                              "train one seed at a time with ascent.train(seed=k)")
        if resume is not None:
            return train_seeds(algo, None, seeds, steps=steps, episodes=episodes, out=resume, progress=progress,
                               resume=True, curves=curves)
        if out is None:
            raise AscentError("seeds=K needs out=DIR (one run directory per seed is written there)")
        if seed is not None:
            if not isinstance(seeds, int):
                raise AscentError(f"seed={seed} with a list of seeds: give the list alone, or seeds=K with seed=S "
                                  "(seeds S to S+K-1)")
            seeds = list(range(seed, seed + seeds))
        return train_seeds(algo, env_id, seeds, steps=steps, episodes=episodes, target=target, out=out,
                           overrides=overrides, config=config, preset=preset, device=device, progress=progress,
                           force=force, curves=curves)
    if resume is not None:
        cfg, run_dir, finished = _resumed_config(Path(resume), algo, steps, episodes)
        if factory is None and (run_dir / "config.toml").read_text().startswith(FACTORY_NOTE):
            raise AscentError(f"{run_dir}'s env was made by a Python factory; resume it from Python with "
                              "ascent.train(resume=..., env=factory)")
        # (the final checkpoint is written after every other file: a run killed before it is not finished)
        if finished and all((run_dir / f).exists() for f in ("model.safetensors", "run.json")):
            if os.access(run_dir, os.W_OK):  # (a finished run on a read-only disk is still readable)
                with rundir.RunLock(run_dir):
                    tidy_after_kill(run_dir, "checkpoint")
            done = _finished_result(run_dir, cfg)
            print(f"{run_dir} is finished ({done.stop_reason}); nothing changed; extend it with: "
                  f"ascent train --resume {run_dir} --steps N", file=sys.stderr)
            return done
    else:
        if env_id is None:
            raise AscentError("give an env id, e.g. ascent train ppo CartPole-v1")
        cfg = fresh_config(algo, env_id, config=config, overrides=overrides, seed=seed, steps=steps,
                           episodes=episodes, target=target, device=device, preset=preset,
                           factory=factory is not None)
        run_dir, finished = None, False  # created only once everything has been checked

    dev = resolve_device(cfg.device)
    torch.set_num_threads(cfg.torch_threads)
    module = ALGORITHMS[cfg.algo]
    # With Ray the envs live in the workers; the learner keeps one env for its spaces only.
    if factory is not None and cfg.eval_every:
        raise AscentError("eval_every makes its own env from the env id; register the factory's env "
                          "(gymnasium.register) and pass its id, or evaluate from on_update")
    if factory is not None and cfg.backend == "ray":
        raise AscentError("an env factory runs in this process only; register the env (gymnasium.register) "
                          "and pass its id to train on Ray")
    if (envs := getattr(factory, "num_envs", None)) is not None:
        # the user's vector env is stepped as it is: its number of envs, in this process, unstacked
        # (over a preset's settings; a setting given for this run that says otherwise is an error)
        fits = {"num_envs": envs, "vector_mode": "sync", "env_workers": 1, "frame_stack": 0}
        given = [f"{k}={getattr(cfg, k)!r}" for k, v in fits.items() if k in (overrides or {}) and getattr(cfg, k) != v]
        if given:
            raise AscentError(f"{', '.join(given)}: the factory makes its own vector env of {envs} envs, stepped as it "
                              "is; leave these out")
        cfg = dataclasses.replace(cfg, **fits)
        try:
            cfg.validate()
        except AscentError as e:  # a preset's settings for another number of envs
            raise AscentError(f"{e} (num_envs={envs}: the vector env's own; preset=None trains on the defaults)") from None
    env = make_env(cfg.env_id, 1 if cfg.backend == "ray" else cfg.num_envs, backend=cfg.env_backend,
                   vector_mode=cfg.vector_mode, device=dev, env_kwargs=cfg.env_kwargs, factory=factory,
                   env_workers=cfg.env_workers, action_masks=cfg.action_masks, frame_stack=cfg.frame_stack)
    try:
        check_observations(cfg, env.image)
        check_sizes(cfg, env.obs_dim, env.action.param_dim)
        if run_dir is None:
            run_dir = Path(out) if out is not None else rundir.default_name(cfg.algo, cfg.env_id, cfg.seed)
            lock, created = rundir.prepare(run_dir, force)
            started: list[bool] = []
            try:
                atomic_write(run_dir / "config.toml", to_toml(cfg, note).encode())
                return _loop(cfg, module, env, dev, run_dir, False, progress, log_every, stop_at_steps,
                             on_start=lambda: started.append(True), on_update=on_update, curves=curves)
            except BaseException:
                if not started:  # a run that fails before its first update leaves no run directory behind
                    rundir.remove_failed_start(run_dir, created)
                raise
            finally:
                lock.release()
        with rundir.RunLock(run_dir):
            tidy_after_kill(run_dir, "checkpoint")
            return _loop(cfg, module, env, dev, run_dir, True, progress, log_every, stop_at_steps, finished=finished,
                         on_update=on_update, curves=curves)
    finally:
        env.close()


FACTORY_NOTE = "# env made by the Python factory"


def _env_source(env: Any, env_kwargs: dict[str, Any] | None) -> tuple[str | None, Any, str]:
    """(the env id to record, a factory or None, a note for config.toml) for what ``train`` was
    given as the env: an id, a ``gymnasium.envs.registration.EnvSpec`` or a factory."""
    if env is None or isinstance(env, str):
        return env, None, ""
    if isinstance(env, gym.envs.registration.EnvSpec):
        if env.id not in gym.registry:
            gym.register(env.id, entry_point=env.entry_point, kwargs=env.kwargs,
                         max_episode_steps=env.max_episode_steps, reward_threshold=env.reward_threshold)
        return env.id, None, ""
    if isinstance(env, gym.Env):
        raise AscentError(f"env= takes an id, an EnvSpec or a factory (env=lambda: gym.make(...)), not an env "
                          f"instance ({type(env).__name__}): ascent makes num_envs copies of it")
    if callable(env):
        kwargs = env_kwargs or {}
        factory = (lambda: env(**kwargs)) if kwargs else env
        name = getattr(env, "__qualname__", type(env).__name__)
        from ascent.envs.user_vector import probed_factory

        factory, spec_id = probed_factory(factory)  # (the user's own vector env is stepped as it is)
        where = f"{getattr(env, '__module__', '?')}.{name}"
        return (spec_id or f"factory:{name}"), factory, (
            f"{FACTORY_NOTE[2:]} {where}, which this file cannot record: rerun or resume it\n"
            f"from Python with the same factory (ascent.train(..., env=factory)); env_id names what it made")
    raise AscentError(f"env= takes an id, an EnvSpec or a factory, not {type(env).__name__}")


def _finished_result(run_dir: Path, cfg: Config) -> RunResult:
    counters = read_counters(run_dir)
    returns = read_csv(run_dir / "episodes.csv").get("return", [])
    return RunResult(run_dir, cfg, counters.steps, counters.episodes, counters.updates, counters.train_seconds,
                     counters.finished.startswith("reached"), counters.finished, list(returns))


def _resumed_config(run_dir: Path, algo: str, steps: int | None, episodes: int | None) -> tuple[Config, Path, bool]:
    """The run's own config, with a new budget where one is given; and whether the run has
    finished and the budget does not extend it (then nothing is left to train)."""
    if not (run_dir / "config.toml").exists():
        raise AscentError(f"cannot resume {run_dir}: no config.toml there; is it a run directory?")
    if not (run_dir / "checkpoint.safetensors").exists():
        raise AscentError(f"cannot resume {run_dir}: it has no checkpoint yet; start it again with --force")
    saved = load_preset(run_dir / "config.toml")
    saved_algo = saved.pop("algo", None)
    if algo and saved_algo and algo != saved_algo:
        raise AscentError(f"{run_dir} is a {saved_algo} run; resume it with: ascent train --resume {run_dir}")
    env_id = saved.pop("env_id", None)
    if not isinstance(saved_algo, str) or not isinstance(env_id, str):
        raise AscentError(f"cannot resume {run_dir}: its config.toml names no algo and env_id")
    cfg = make_config(saved_algo, env_id, saved, preset=None)
    counters = read_counters(run_dir)
    budget = ""
    cap = budget_cap()
    if cap is not None:
        steps = None if steps is None else min(steps, counters.steps + cap)
        episodes = None if episodes is None else min(episodes, counters.episodes + max(1, cap // 50))
    if steps is not None:
        if steps <= counters.steps:
            raise AscentError(f"--steps {steps:,} does not extend {run_dir}, which has done {counters.steps:,} steps")
        budget = f"step budget {cfg.total_steps:,} -> {steps:,}"
        cfg = dataclasses.replace(cfg, total_steps=steps, total_episodes=0)
    elif episodes is not None:
        if episodes <= counters.episodes:
            raise AscentError(f"--episodes {episodes:,} does not extend {run_dir}, which has done "
                              f"{counters.episodes:,} episodes")
        budget = f"episode budget {cfg.total_episodes or 'none'} -> {episodes:,}"
        cfg = dataclasses.replace(cfg, total_episodes=episodes, total_steps=max(cfg.total_steps, 2**62))
    if budget:
        cfg.validate()  # config.toml takes the new budget once the checkpoint has loaded (_loop_body)
        print(f"extending {run_dir}: {budget}", file=sys.stderr)
    return cfg, run_dir, bool(counters.finished) and not budget


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _loop(cfg: Config, module: Any, env: Any, dev: torch.device, run_dir: Path, resuming: bool,
          show_progress: bool, log_every: int, stop_at_steps: int | None = None,
          on_start: Callable[[], None] = lambda: None, finished: bool = False,
          on_update: Callable[[UpdateEvent], bool | None] | None = None, curves: bool = True) -> RunResult:
    _seed_everything(cfg.seed)
    policy = build_policy(cfg, env.obs_dim, env.action, env.image).to(dev)
    optimizers = module.make_optimizers(policy, cfg)
    if cfg.backend == "ray":
        from ascent.distributed.ray_collector import RayCollector

        collector: Any = RayCollector(cfg, policy, workers=cfg.workers, address=cfg.ray_address)
    else:
        collector = Collector(env, policy, seed=cfg.seed, gamma=cfg.gamma, scale_rewards=cfg.scale_rewards, device=dev)
    try:
        return _loop_body(cfg, module, env, dev, run_dir, resuming, show_progress, log_every, stop_at_steps,
                          policy, optimizers, collector, on_start, finished, on_update, curves)
    finally:
        if cfg.backend == "ray":
            collector.close()


def _loop_body(cfg: Config, module: Any, env: Any, dev: torch.device, run_dir: Path, resuming: bool,
               show_progress: bool, log_every: int, stop_at_steps: int | None, policy: ActorCritic,
               optimizers: dict[str, Any], collector: Any, on_start: Callable[[], None],
               finished: bool, on_update: Callable[[UpdateEvent], bool | None] | None, curves: bool) -> RunResult:
    counters, saved_gradient = Counters(), None
    if resuming:
        counters, message, saved_gradient = restore(run_dir, cfg, policy, optimizers, collector, env, dev)
        print(message, file=sys.stderr)
        saved = (run_dir / "config.toml").read_text()
        note = "\n".join(line[2:] for line in saved.splitlines() if line.startswith("# "))
        text = to_toml(cfg, note)
        if saved != text:  # a new budget (see _resumed_config)
            atomic_write(run_dir / "config.toml", text.encode())
    recorder = Recorder(run_dir, cfg, show_progress, log_every, resuming)
    gradient = Gradient(getattr(module, "minibatch_loss", module.loss), policy, cfg, accelerate=True)
    if saved_gradient is not None:
        gradient.resume(saved_gradient)  # a run that fell back to autograd stays there
    target = cfg.target_return if cfg.target_return is not None else env.reward_threshold
    mask = getattr(env, "action_mask", None)  # where the env gives its action mask (ascent.envs.masks)
    meta = {"algo": cfg.algo, "env_id": cfg.env_id, "versions": versions(dev), "gradient": gradient.record(),
            "target": target if target is not None and math.isfinite(target) else None, "action_masks": mask}
    if not finished:
        atomic_write(run_dir / "run.json", json.dumps(meta, indent=1).encode())
        if show_progress:
            print(gradient.describe(), file=sys.stderr)
            if mask is not None:
                from ascent.envs.masks import SOURCES

                print(f"action masks: {cfg.env_id} gives them through {SOURCES[mask]}; a masked action has probability 0 "
                      "(--set action_masks=false ignores them)", file=sys.stderr)
    start = time.perf_counter() - counters.train_seconds
    drawer = CurvesDrawer(enabled=curves)
    try:
        return _train_until_stop(cfg, module, env, dev, run_dir, stop_at_steps, policy, optimizers, collector,
                                 counters, recorder, gradient, meta, start, drawer, on_start, finished, on_update)
    finally:
        drawer.close()
        recorder.release()


def _train_until_stop(cfg: Config, module: Any, env: Any, dev: torch.device, run_dir: Path,
                      stop_at_steps: int | None, policy: ActorCritic, optimizers: dict[str, Any], collector: Any,
                      counters: Counters, recorder: Recorder, gradient: Gradient, meta: dict[str, Any],
                      start: float, drawer: CurvesDrawer, on_start: Callable[[], None], finished: bool,
                      on_update: Callable[[UpdateEvent], bool | None] | None) -> RunResult:
    target = cfg.target_return if cfg.target_return is not None else env.reward_threshold
    if finished:  # killed after its final checkpoint: only the files written after it are left to write
        stop_reason = counters.finished
    else:
        counters.finished = ""
        threads = update_threads(cfg)  # the run's share of the cores does not change while it runs
        best = best_evaluation(run_dir)  # a resumed run keeps the best model it had
        with StopFlag() as stop:
            while True:
                steps_before = counters.steps
                metrics = _iteration(cfg, module, policy, optimizers, collector, gradient, counters, recorder, start,
                                     threads)
                on_start()  # one update done: from here on the run directory holds a run
                if not all(math.isfinite(v) for k, v in metrics.items() if k.startswith("loss/")):
                    bad = ", ".join(f"{k}={v}" for k, v in metrics.items() if k.startswith("loss/"))
                    raise AscentError(
                        f"loss diverged at update {counters.updates} ({bad}); the last good checkpoint is kept "
                        f"in {run_dir}; lower lr or set max_grad_norm"
                    )
                if cfg.diagnose_every and counters.updates % cfg.diagnose_every == 0:
                    start += _diagnose(cfg, policy, run_dir, counters)  # diagnosis is not training time
                evaluation = None
                if cfg.eval_every and counters.steps // cfg.eval_every > steps_before // cfg.eval_every:
                    began = time.perf_counter()
                    evaluation = _evaluate_now(cfg, policy, counters, recorder)
                    if evaluation > best:  # as EvalCallback's best_model
                        best = evaluation
                        save_model(run_dir, policy, cfg, env, dev, name="best_model", evaluation={
                            "step": counters.steps, "update": counters.updates, "mean_return": evaluation})
                    start += time.perf_counter() - began  # nor is evaluation
                stop_reason = _stop_reason(cfg, counters, recorder.avg100, target, stop_at_steps, stop.signal)
                if on_update is not None and on_update(UpdateEvent(
                        counters.updates, counters.steps, counters.episodes, counters.train_seconds, recorder.avg100,
                        recorder.recent_mean(), metrics, run_dir, evaluation)) is False and not stop_reason:
                    stop_reason = "stopped by on_update"
                if stop_reason.startswith("reached") and cfg.target_return is None:
                    stop_reason += (f" ({cfg.env_id}'s registered reward threshold; --target none, or "
                                    "target=None, trains to the budget)")
                if stop_reason:
                    break
                if cfg.checkpoint_every and counters.updates % cfg.checkpoint_every == 0:
                    recorder.sync()
                    save_checkpoint(run_dir, cfg, policy, optimizers, collector, env, counters, gradient.record())
        if not stop_reason.startswith(("paused", "stopped by")):  # (a callback's stop can be resumed too)
            counters.finished = stop_reason  # a resume of this checkpoint has nothing left to train

    recorder.close(counters)
    save_model(run_dir, policy, cfg, env, dev)
    meta["gradient"] = gradient.record()  # with the self-check's outcome
    atomic_write(run_dir / "run.json", json.dumps(meta, indent=1).encode())
    _draw_curves(run_dir, drawer)
    if not finished:
        # last: the checkpoint that says "finished" is written only once every other file is, so a
        # kill before it resumes from the previous checkpoint and writes them all again
        save_checkpoint(run_dir, cfg, policy, optimizers, collector, env, counters, gradient.record())
    result = RunResult(run_dir, cfg, counters.steps, counters.episodes, counters.updates,
                       counters.train_seconds, stop_reason.startswith("reached"), stop_reason, recorder.returns)
    if (signum := stopping_signal(stop_reason)) is not None:
        print(stopped_message(signum, run_dir), file=sys.stderr)
        raise SignalStop(signum, result)
    return result


_cores_per_run: int | None = None


def share_cores(cores: int | None) -> int | None:
    """The cores one run in this process may take for its update at ``update_threads = -1``: a pool
    that trains several runs at once (many seeds, a sweep's or a tuning's trials) sets each worker's
    share (None: every core the process may use). Returns the share it replaces."""
    global _cores_per_run
    previous, _cores_per_run = _cores_per_run, cores
    return previous


def update_threads(cfg: Config) -> int:
    """Torch threads for the update: during it the envs wait, so the cores they stepped on are free
    (the Nature CNN's forward and backward on 256 frames: 255 ms on one thread, 140 ms on two)."""
    if cfg.update_threads > 0:
        return cfg.update_threads
    if cfg.update_threads == 0:
        return cfg.torch_threads
    return max(1, _cores_per_run or cpu_cores())


@contextlib.contextmanager
def _threads(n: int) -> Iterator[None]:
    before = torch.get_num_threads()
    if n == before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _iteration(cfg: Config, module: Any, policy: ActorCritic, optimizers: dict[str, Any], collector: Any,
               gradient: Gradient, counters: Counters, recorder: Recorder, start: float,
               threads: int) -> dict[str, float]:
    """collect -> estimate -> update (on ``threads`` torch threads) -> record, once."""
    progress = min(counters.steps / cfg.total_steps, 1.0)
    rollout = collector.collect_episodes() if cfg.rollout == "episodes" else collector.collect(cfg.num_steps)
    with _threads(threads):
        if hasattr(module, "update_from_rollout"):  # it estimates itself (an accelerator may fuse the two)
            metrics = module.update_from_rollout(policy, optimizers, rollout, cfg, progress, gradient)
        else:
            batch = module.estimate(add_values(policy, rollout), cfg)
            metrics = module.update(policy, optimizers, batch, cfg, progress, gradient)
    metrics.update(collector.stats())
    step0 = counters.steps
    counters.steps += rollout.num_steps
    counters.updates += 1
    counters.train_seconds = time.perf_counter() - start
    recorder.record(counters, step0, rollout.episodes, metrics)
    return metrics


def _stop_reason(cfg: Config, counters: Counters, avg100: float | None, target: float | None,
                 stop_at_steps: int | None, signum: int | None) -> str:
    """Why the run stops now, or ""."""
    if target is not None and avg100 is not None and avg100 >= target:
        return f"reached a 100-episode average of {avg100:.1f} >= {target:g}"
    if counters.steps >= cfg.total_steps:
        return f"step budget {cfg.total_steps:,} reached"
    if cfg.total_episodes and counters.episodes >= cfg.total_episodes:
        return f"episode budget {cfg.total_episodes:,} reached"
    if stop_at_steps is not None and counters.steps >= stop_at_steps:
        return f"paused at {counters.steps:,} steps"
    if signum is not None:
        return signal_stop_reason(signum)
    return ""


def _evaluate_now(cfg: Config, policy: ActorCritic, counters: Counters, recorder: Recorder) -> float:
    """``eval_every``: ``eval_episodes`` episodes of the current policy on a fresh env (the seeds
    ``ascent eval`` uses), recorded; returns their mean return. The training RNG is set aside, so
    a run evaluates without changing what it trains."""
    from ascent.evaluate import run_episodes

    returns = run_episodes(policy, cfg.env_id, cfg.eval_episodes, deterministic=cfg.eval_deterministic,
                           env_kwargs=cfg.env_kwargs, frame_stack=cfg.frame_stack)  # (on a random stream of its own)
    return recorder.record_evaluation(counters, returns)


def _diagnose(cfg: Config, policy: ActorCritic, run_dir: Path, counters: Counters) -> float:
    """Gradient diagnostics into diagnostics.csv; returns the seconds it took."""
    from ascent.diagnostics import diagnose, write_csv

    began = time.perf_counter()
    stats = diagnose(policy, cfg.env_id, batches=cfg.diagnose_batches, episodes=cfg.diagnose_episodes, gamma=cfg.gamma,
                     env_kwargs=cfg.env_kwargs, frame_stack=cfg.frame_stack)
    write_csv(run_dir / "diagnostics.csv", counters.steps, stats)
    return time.perf_counter() - began


def _draw_curves(run_dir: Path, drawer: CurvesDrawer) -> None:
    try:
        drawer.draw([run_dir], run_dir / "curves.png")
    except Exception as e:  # noqa: BLE001 - a plot must never cost the run
        print(f"warning: could not draw curves.png: {e}", file=sys.stderr)
    if (run_dir / "diagnostics.csv").exists():
        from ascent.diagnostics import plot_diagnostics

        plot_diagnostics(run_dir / "diagnostics.csv", run_dir / "diagnostics.png")

"""The one training loop: collect -> estimate -> update -> log -> checkpoint -> stop?"""

from __future__ import annotations

import collections
import json
import math
import platform
import random
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import ascent
from ascent.algos import ALGORITHMS
from ascent.checkpoint import flatten_state, load_tensors, save_tensors, unflatten_state
from ascent.config import Config, load_preset, make_config, to_dict, to_toml
from ascent.envs import make_env
from ascent.errors import AscentError
from ascent.logging import CsvLog, Progress, read_csv, truncate_csv
from ascent.policy import ActorCritic
from ascent.rollout import Collector, add_values

__all__ = ["train", "RunResult", "resolve_device", "build_policy"]

_RUN_FILES = ("config.toml", "episodes.csv", "updates.csv", "model.safetensors", "checkpoint.safetensors")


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
            f"{self.steps:,} steps, {self.episodes:,} episodes, {self.updates:,} updates in "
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


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise AscentError(f"device {name!r} requested but CUDA is not available here; use --device cpu")
    return torch.device(name)


def check_observations(cfg: Config, image: dict | None) -> None:
    if image is not None and cfg.normalize_obs:
        raise AscentError(f"{cfg.env_id} has image observations, which are scaled by 1/255; "
                          "set normalize_obs=false")


def build_policy(cfg: Config, obs_dim: int, action: Any, image: dict | None = None) -> ActorCritic:
    critic = getattr(cfg, "baseline", "value") != "none"
    check_observations(cfg, image)
    return ActorCritic(
        obs_dim,
        action,
        hidden=cfg.hidden_sizes,
        activation=cfg.activation,
        critic=critic,
        log_std_init=cfg.log_std_init,
        normalize_obs=cfg.normalize_obs,
        image=image,
    )


def _versions(device: torch.device) -> dict[str, str]:
    return {
        "ascent": ascent.__version__,
        "torch": torch.__version__,
        "gymnasium": gym.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "device": str(device) if device.type == "cpu" else f"{device} ({torch.cuda.get_device_name(device)})",
    }


def _prepare_run_dir(out: str | Path | None, cfg: Config, force: bool) -> Path:
    if out is None:
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        out = Path("runs") / f"{cfg.algo}-{cfg.env_id.split(':')[-1]}-s{cfg.seed}-{stamp}"
    run_dir = Path(out)
    if run_dir.exists() and not run_dir.is_dir():
        raise AscentError(f"run directory {run_dir} is a file; choose another --out")
    if run_dir.exists() and any(run_dir.iterdir()):
        if not force:
            raise AscentError(
                f"run directory {run_dir} is not empty; pass --resume {run_dir} to continue it, "
                "--force to replace it, or choose another --out"
            )
        if not any((run_dir / f).exists() for f in _RUN_FILES):
            raise AscentError(f"--force refuses to clear {run_dir}: it does not look like an ascent run directory")
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    return run_dir


class _StopFlag:
    """SIGINT/SIGTERM set a flag; the loop finishes the current update, saves, and exits."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> _StopFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signal is not None:  # a second Ctrl-C: stop at once
            raise KeyboardInterrupt
        self.signal = signum

    def __exit__(self, *exc: Any) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def train(
    algo: str,
    env_id: str | None = None,
    *,
    seed: int | None = None,
    steps: int | None = None,
    episodes: int | None = None,
    target: float | None = None,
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
) -> Any:
    """Train ``algo`` on ``env_id`` and return the run's result; every file lands in the run directory.

    ``overrides`` are config fields (as ``--set key=value``); ``config`` is a TOML file of them (a
    run's own ``config.toml`` reruns it exactly); ``resume`` continues a run from its checkpoint.
    ``stop_at_steps`` pauses the run (checkpointed, resumable) once that many env steps are done,
    without touching schedules tied to ``total_steps``: for training in chunks.
    ``seeds=K`` (or a list of seeds) trains K independent agents batched in one process
    (``ascent.multiseed.train_seeds``; reinforce, a2c, ppo) and returns a ``MultiSeedResult``.
    """
    if seeds is not None:
        from ascent.multiseed import train_seeds

        if env_id is None or out is None:
            raise AscentError("seeds=K needs an env id and out=DIR (one sub-directory per seed)")
        return train_seeds(algo, env_id, seeds, steps=steps, out=out, overrides=overrides,
                           preset=preset if isinstance(preset, str) or preset is None else str(preset),
                           device=device, progress=progress)
    if resume is not None:
        run_dir = Path(resume)
        if not (run_dir / "config.toml").exists():
            raise AscentError(f"cannot resume {run_dir}: no config.toml there; is it a run directory?")
        if not (run_dir / "checkpoint.safetensors").exists():
            raise AscentError(f"cannot resume {run_dir}: it has no checkpoint yet; start it again with --force")
        saved = load_preset(run_dir / "config.toml")
        algo = saved.pop("algo", algo)
        env_id = saved.pop("env_id")
        cfg = make_config(algo, env_id, {**saved, **(overrides or {})}, preset=None)
    else:
        if env_id is None:
            raise AscentError("give an env id, e.g. ascent train ppo CartPole-v1")
        values = dict(load_preset(config)) if config is not None else {}
        values.pop("env_id", None)
        if values.pop("algo", algo) != algo:
            raise AscentError(f"config file {config} is for another algorithm; run it with its own algorithm")
        values.update(overrides or {})
        explicit = {"seed": seed, "total_steps": steps, "total_episodes": episodes, "target_return": target, "device": device}
        values.update({k: v for k, v in explicit.items() if v is not None})
        if steps is not None and episodes is None and algo == "reinforce":
            values.setdefault("total_episodes", 0)  # --steps alone means a step budget
        cfg = make_config(algo, env_id, values, preset=None if config is not None else preset)
        run_dir = None  # created only once everything has been checked

    dev = resolve_device(cfg.device)
    torch.set_num_threads(cfg.torch_threads)
    module = ALGORITHMS[cfg.algo]
    # With Ray the envs live in the workers; the learner keeps one env for its spaces only.
    env = make_env(cfg.env_id, 1 if cfg.backend == "ray" else cfg.num_envs, backend=cfg.env_backend,
                   vector_mode=cfg.vector_mode, device=dev)
    try:
        check_observations(cfg, env.image)
        if run_dir is None:
            run_dir = _prepare_run_dir(out, cfg, force)
            (run_dir / "config.toml").write_text(to_toml(cfg))
        return _loop(cfg, module, env, dev, run_dir, resume is not None, progress, log_every, stop_at_steps)
    finally:
        env.close()


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _loop(cfg: Config, module: Any, env: Any, dev: torch.device, run_dir: Path, resuming: bool,
          show_progress: bool, log_every: int, stop_at_steps: int | None = None) -> RunResult:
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
                          policy, optimizers, collector)
    finally:
        if cfg.backend == "ray":
            collector.close()


def _loop_body(cfg: Config, module: Any, env: Any, dev: torch.device, run_dir: Path, resuming: bool,
               show_progress: bool, log_every: int, stop_at_steps: int | None, policy: ActorCritic,
               optimizers: dict[str, Any], collector: Any) -> RunResult:
    target = cfg.target_return if cfg.target_return is not None else env.reward_threshold
    counters: dict[str, Any] = {"steps": 0, "episodes": 0, "updates": 0, "train_seconds": 0.0}
    recent: collections.deque[float] = collections.deque(maxlen=100)
    all_returns: list[float] = []

    if resuming:
        message = _restore(run_dir, cfg, policy, optimizers, collector, env, counters, dev)
        eps = read_csv(run_dir / "episodes.csv")
        all_returns = list(eps.get("return", []))
        recent.extend(all_returns[-100:])
        print(message, file=sys.stderr)

    ep_log = CsvLog(run_dir / "episodes.csv", ["step", "episode", "return", "length", "time"])
    up_log = CsvLog(run_dir / "updates.csv")
    meta = {"algo": cfg.algo, "env_id": cfg.env_id, "versions": _versions(dev)}
    (run_dir / "run.json").write_text(json.dumps(meta, indent=1))
    bar = Progress(enabled=show_progress)
    tb = _tensorboard(run_dir) if cfg.tensorboard else None
    episode_mode = cfg.rollout == "episodes"
    stop_reason = ""
    solved = False
    start = time.perf_counter() - counters["train_seconds"]
    avg100: float | None = None

    with _StopFlag() as stop:
        while True:
            progress = min(counters["steps"] / cfg.total_steps, 1.0)
            rollout = collector.collect_episodes() if episode_mode else collector.collect(cfg.num_steps)
            # an algorithm may estimate and update in one call (A2C's compiled step); None: it does not here
            fused = getattr(module, "update_from_rollout", None)
            metrics = fused(policy, optimizers, rollout, cfg, progress) if fused is not None else None
            if metrics is None:
                batch = module.estimate(add_values(policy, rollout), cfg)
                metrics = module.update(policy, optimizers, batch, cfg, progress)
            metrics.update(collector.stats())
            if not all(math.isfinite(v) for k, v in metrics.items() if k.startswith("loss/")):
                bad = ", ".join(f"{k}={v}" for k, v in metrics.items() if k.startswith("loss/"))
                raise AscentError(
                    f"loss diverged at update {counters['updates'] + 1} ({bad}); the last good checkpoint is kept "
                    f"in {run_dir}; lower lr or set max_grad_norm"
                )
            step0 = counters["steps"]
            counters["steps"] += rollout.num_steps
            counters["updates"] += 1
            now = time.perf_counter()
            counters["train_seconds"] = now - start
            rows = []
            for ret, length in rollout.episodes:
                counters["episodes"] += 1
                recent.append(ret)
                all_returns.append(ret)
                rows.append({"step": step0 + length, "episode": counters["episodes"], "return": ret,
                             "length": length, "time": round(counters["train_seconds"], 4)})
            ep_log.write(rows)
            if rows or avg100 is None:  # the average moves only when an episode ends
                avg100 = math.fsum(recent) / 100 if len(recent) == 100 else None
            sps = counters["steps"] / max(counters["train_seconds"], 1e-9)
            if counters["updates"] % log_every == 0:
                up_log.write([{"update": counters["updates"], "step": counters["steps"], "episode": counters["episodes"],
                               "time": round(counters["train_seconds"], 4), "train/steps_per_second": round(sps, 1),
                               "rollout/avg100": avg100 if avg100 is not None else float("nan"), **metrics}])
            bar.update(counters["steps"], cfg.total_steps, counters["episodes"], avg100, sps,
                       total_episodes=cfg.total_episodes)
            if tb is not None:
                for row in rows:
                    tb.add_scalar("episode/return", row["return"], row["step"])
                    tb.add_scalar("episode/length", row["length"], row["step"])
                for key, value in {**metrics, "train/steps_per_second": sps}.items():
                    tb.add_scalar(key, value, counters["steps"])
            if cfg.diagnose_every and counters["updates"] % cfg.diagnose_every == 0:
                from ascent.diagnostics import diagnose, write_csv

                stats = diagnose(policy, cfg.env_id, batches=cfg.diagnose_batches, episodes=cfg.diagnose_episodes,
                                 gamma=cfg.gamma)
                write_csv(run_dir / "diagnostics.csv", counters["steps"], stats)
                start += time.perf_counter() - now  # diagnosis is not training time

            if target is not None and avg100 is not None and avg100 >= target:
                stop_reason, solved = f"reached a 100-episode average of {avg100:.1f} >= {target:g}", True
            elif counters["steps"] >= cfg.total_steps:
                stop_reason = f"step budget {cfg.total_steps:,} reached"
            elif cfg.total_episodes and counters["episodes"] >= cfg.total_episodes:
                stop_reason = f"episode budget {cfg.total_episodes:,} reached"
            elif stop_at_steps is not None and counters["steps"] >= stop_at_steps:
                stop_reason = f"paused at {counters['steps']:,} steps"
            elif stop.signal is not None:
                stop_reason = f"stopped by {signal.Signals(stop.signal).name}"
            if stop_reason:
                break
            if cfg.checkpoint_every and counters["updates"] % cfg.checkpoint_every == 0:
                ep_log.sync()
                up_log.sync()
                _save_checkpoint(run_dir, cfg, policy, optimizers, collector, env, counters)

    bar.update(counters["steps"], cfg.total_steps, counters["episodes"], float(np.mean(recent)) if recent else None,
               counters["steps"] / max(counters["train_seconds"], 1e-9), force=True, total_episodes=cfg.total_episodes)
    bar.close()
    if tb is not None:
        tb.close()
    ep_log.sync()
    up_log.sync()
    ep_log.close()
    up_log.close()
    _save_checkpoint(run_dir, cfg, policy, optimizers, collector, env, counters)
    save_model(run_dir, policy, cfg, env, dev)
    try:
        from ascent.plots import save_curves

        save_curves(run_dir)
    except Exception as e:  # noqa: BLE001 - a plot must never cost the run
        print(f"warning: could not draw curves.png: {e}", file=sys.stderr)
    if (run_dir / "diagnostics.csv").exists():
        from ascent.diagnostics import plot_diagnostics

        plot_diagnostics(run_dir / "diagnostics.csv", run_dir / "diagnostics.png")
    if stop_reason.startswith("stopped by"):
        print(f"{stop_reason}: checkpoint saved; continue with: ascent train --resume {run_dir}", file=sys.stderr)
    return RunResult(run_dir, cfg, counters["steps"], counters["episodes"], counters["updates"],
                     counters["train_seconds"], solved, stop_reason, all_returns)


def _tensorboard(run_dir: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise AscentError("--tensorboard needs TensorBoard: pip install 'ascent[tensorboard]'") from None
    return SummaryWriter(str(run_dir / "tb"))


def save_model(run_dir: Path, policy: ActorCritic, cfg: Config, env: Any, dev: torch.device) -> None:
    meta = {
        "algo": cfg.algo,
        "env_id": cfg.env_id,
        "obs_dim": env.obs_dim,
        "action": env.action.to_dict(),
        "image": env.image,
        "flatten_obs": env.flatten_obs,
        "config": to_dict(cfg),
        "versions": _versions(dev),
    }
    save_tensors(run_dir / "model", policy.state_dict(), meta, "model")


def _rng_state() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    np_state: Any = np.random.get_state()  # the legacy tuple
    py_state = random.getstate()
    tensors: dict[str, torch.Tensor] = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        tensors["rng.cuda"] = torch.cuda.get_rng_state()
    return tensors, {
        "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "python": [py_state[0], list(py_state[1]), py_state[2]],
    }


def _save_checkpoint(run_dir: Path, cfg: Config, policy: ActorCritic, optimizers: dict[str, Any],
                     collector: Collector, env: Any, counters: dict[str, Any]) -> None:
    tensors: dict[str, torch.Tensor] = {f"policy.{k}": v for k, v in policy.state_dict().items()}
    opt_meta = {name: flatten_state(f"opt.{name}", opt.state_dict(), tensors) for name, opt in optimizers.items()}
    rng_tensors, rng_meta = _rng_state()
    tensors.update(rng_tensors)
    if collector._obs is not None:
        tensors["collector.obs"] = collector._obs
    if collector.scaler is not None:
        tensors.update({f"scaler.{k}": v for k, v in collector.scaler.norm.state_dict().items()})
    ep_rows = counters["episodes"]
    meta = {
        "algo": cfg.algo,
        "counters": dict(counters),
        "rows": {"episodes": ep_rows, "updates": counters["updates"]},
        "optimizers": opt_meta,
        "rng": rng_meta,
        "collector": collector.state(),
        "env": None if cfg.backend == "ray" else env.get_state(),
    }
    save_tensors(run_dir / "checkpoint", tensors, meta, "checkpoint")


def _restore(run_dir: Path, cfg: Config, policy: ActorCritic, optimizers: dict[str, Any], collector: Collector,
             env: Any, counters: dict[str, Any], dev: torch.device) -> str:
    tensors, meta = load_tensors(run_dir / "checkpoint", "checkpoint")
    if meta.get("algo") != cfg.algo:
        raise AscentError(f"checkpoint in {run_dir} is for {meta.get('algo')}, config for {cfg.algo}")
    try:
        policy.load_state_dict({k[len("policy."):]: v.to(dev) for k, v in tensors.items() if k.startswith("policy.")})
        for name, opt in optimizers.items():
            opt.load_state_dict(unflatten_state(meta["optimizers"][name], tensors))
    except (RuntimeError, KeyError, ValueError) as e:
        raise AscentError(f"checkpoint in {run_dir} does not fit this config ({str(e).splitlines()[0]})") from None
    counters.update(meta["counters"])
    truncate_csv(run_dir / "episodes.csv", meta["rows"]["episodes"])
    truncate_csv(run_dir / "updates.csv", meta["rows"]["updates"])
    torch.set_rng_state(tensors["rng.torch"])
    if "rng.cuda" in tensors and torch.cuda.is_available():
        torch.cuda.set_rng_state(tensors["rng.cuda"])
    n = meta["rng"]["numpy"]
    np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    p = meta["rng"]["python"]
    random.setstate((p[0], tuple(p[1]), p[2]))
    if collector.scaler is not None:
        collector.scaler.norm.load_state_dict({k[len("scaler."):]: v for k, v in tensors.items() if k.startswith("scaler.")})
    obs = tensors.get("collector.obs")
    env_state = meta.get("env")
    done_at = f"update {counters['updates']}, step {counters['steps']:,}"
    if env_state is not None:
        env.reset(seed=cfg.seed)
        env.set_state(env_state)
        collector.load(meta["collector"], obs.to(dev) if obs is not None else None)
        return f"resumed {run_dir} at {done_at} with the exact environment state"
    collector.load({**meta["collector"], "seed": cfg.seed + counters["updates"]}, None)
    return (f"resumed {run_dir} at {done_at}; this env's state cannot be copied, "
            "so collection starts fresh episodes (the episode in progress at the checkpoint is dropped)")

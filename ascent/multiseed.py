"""Many seeds through the one training loop: ``--seeds K`` trains K ordinary runs, ``OUT/seed_k``.

Each seed is exactly the single run with that seed (``ascent.train(..., seed=k)``): the same
collector, the same ``loss()`` and accelerator, the same checkpoints and resume, so every
algorithm (TRPO included) and every option (``target_kl``, ``normalize_obs``, image observations)
works with many seeds, and ``seeds=[s]`` reproduces the single run with seed ``s`` bit for bit.
The runs share the machine through a pool of worker processes, one per core by default, forked
from this one after torch is imported, so no run pays the import again. The seeds' curves are drawn
once, all in one figure, ``OUT/curves.png`` (against env steps), by a helper process that warms up
at a low priority while the runs train; ``ascent plot OUT/seed_k`` draws any one seed's own.
Resume a multi-seed run
as a whole (``train_seeds(..., resume=OUT)``: every unfinished seed continues from its own
checkpoint) or one seed at a time (``ascent train --resume OUT/seed_k``).
"""

from __future__ import annotations

import multiprocessing
import os
import re
import shutil
import signal
import sys
import time
from pathlib import Path
from typing import Any

from ascent import rundir
from ascent.config import fresh_config
from ascent.envs.gym_adapter import cpu_cores
from ascent.errors import AscentError
from ascent.plots import CurvesDrawer
from ascent.stopping import stopping_signal

__all__ = ["train_seeds", "MultiSeedResult"]


class MultiSeedResult:
    """The K runs of a multi-seed run; each ``seed_dirs[k]`` is an ordinary run directory."""

    def __init__(self, run_dir: Path, seeds: list[int], final_avg100: list[float | None], seconds: float,
                 steps: list[int]) -> None:
        self.run_dir, self.seeds, self.final_avg100, self.train_seconds = run_dir, seeds, final_avg100, seconds
        self.steps = steps

    @property
    def seed_dirs(self) -> list[Path]:
        return [self.run_dir / f"seed_{s}" for s in self.seeds]

    def __str__(self) -> str:
        done = [a for a in self.final_avg100 if a is not None]
        return (f"{len(self.seeds)} seeds: {sum(self.steps):,} steps in all in {self.train_seconds:.1f} s of wall time "
                f"({sum(self.steps) / max(self.train_seconds, 1e-9):,.0f} steps/s in all); final 100-episode "
                f"averages {', '.join(f'{a:.0f}' for a in done) or 'n/a'}; run directory {self.run_dir}")


def _worker_start(cores: int) -> None:
    """A pool worker starts with SIGTERM's default action. The pool ends its idle workers with
    SIGTERM, and a handler they inherit from this process (Ray's driver installs one, and so might
    the user's program) would keep them alive: the pool's join would wait for ever. While a
    worker trains a seed, ``train`` has its own handler, which checkpoints and stops."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    from ascent.train import share_cores

    share_cores(cores)  # update_threads = -1 takes this worker's share, not every core


def _at_once(workers: int | None, runs: int) -> int:
    """How many of ``runs`` seeds train at the same time: one per core, or ``workers``."""
    return max(1, min(workers or os.cpu_count() or 1, runs))


def _one(job: dict[str, Any]) -> dict[str, Any]:
    """One seed's run, in a worker: the single-run trainer, nothing else."""
    import ascent

    try:
        run = ascent.train(**job)
    except AscentError as e:
        return {"error": str(e)}
    return {"steps": run.steps, "avg100": run.avg100, "stop": run.stop_reason, "seconds": run.train_seconds}


def _continue_every_seed(run_dir: Path) -> None:
    """After a signal stopped seeds, each saved (their own lines name their directories)."""
    print(f"every seed continues with: ascent train --resume {run_dir}", file=sys.stderr)


def prepare_seeds_directory(run_dir: Path, force: bool) -> None:
    """``run_dir`` made ready for a new multi-seed run (control or text): created, or found empty,
    or with ``force`` cleared of an earlier run."""
    if run_dir.exists() and any(run_dir.iterdir()):
        if not force:
            raise AscentError(f"run directory {run_dir} is not empty; pass --resume {run_dir} to continue it, "
                              "--force to replace it, or choose another --out")
        _clear_run_directory(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)


def _clear_run_directory(run_dir: Path) -> None:
    """Empty ``run_dir`` for a new multi-seed run (``force``). Refused where it holds anything ascent
    did not write, or a run that is still training (its lock is held)."""
    def seed_dir(name: str) -> bool:
        return re.fullmatch(r"seed_\d+/", name) is not None

    others = rundir.foreign_files(run_dir)  # what a single run would not have written
    seeds = [run_dir / name[:-1] for name in others if seed_dir(name)]
    own = ("seeds.json", "report.md", "report.csv", "report.png")  # beside the seeds (ascent report OUT writes the last three)
    foreign = [name for name in others if name not in own and not seed_dir(name)]
    foreign += [f"{d.name}/{name}" for d in seeds for name in rundir.foreign_files(d)]
    if foreign:
        shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
        raise AscentError(f"--force refuses to clear {run_dir}: it holds files ascent did not write ({shown}); "
                          "move them or choose another --out")
    locks: list[rundir.RunLock] = []
    try:
        for d in [run_dir, *seeds]:
            if (d / rundir.LOCK).exists():
                locks.append(rundir.RunLock(d))  # "in use by another ascent process" while it trains
        for p in run_dir.iterdir():
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    finally:
        for lock in locks:
            lock.release()


def train_seeds(
    algo: str,
    env_id: str | None,
    seeds: int | list[int],
    *,
    steps: int | None = None,
    out: str | Path,
    overrides: dict[str, Any] | None = None,
    preset: str | Path | None = "auto",
    device: str | None = None,
    progress: bool = True,
    workers: int | None = None,
    resume: bool = False,
    episodes: int | None = None,
    target: float | str | None = "auto",
    force: bool = False,
    config: str | Path | None = None,
    curves: bool = True,
) -> MultiSeedResult:
    """Train (or with ``resume``, continue) one run per seed under ``out``; returns their summary.
    ``config`` is a TOML file of config fields, as ``ascent.train``'s; ``force`` replaces what an
    earlier run left in ``out`` (ascent's files only); ``curves=False`` skips ``out/curves.png``."""
    seed_list = list(range(seeds)) if isinstance(seeds, int) else list(seeds)
    if len(seed_list) < 1 or len(set(seed_list)) != len(seed_list):
        raise AscentError(f"seeds must be distinct and at least one, got {seed_list}")
    run_dir = Path(out)
    if resume:
        saved = rundir.read_seeds_file(run_dir)
        if saved is None:
            raise AscentError(f"cannot resume {run_dir}: no seeds.json there; is it a multi-seed run?")
        seed_list = list(saved["seeds"])
        # a seed the run stopped before (no checkpoint) starts from the config every seed shares,
        # which the first seed to start wrote before its first update
        shared = next((run_dir / f"seed_{s}" / "config.toml" for s in seed_list
                       if (run_dir / f"seed_{s}" / "config.toml").exists()), None)
        if shared is None:
            raise AscentError(f"cannot resume {run_dir}: none of its seeds has started; start it again with --force")
        jobs = [{"algo": saved["algo"], "resume": run_dir / f"seed_{s}", "steps": steps, "episodes": episodes,
                 "progress": False, "curves": False}
                if (run_dir / f"seed_{s}" / "checkpoint.safetensors").exists() else
                {"algo": saved["algo"], "env_id": saved["env_id"], "seed": s, "config": shared, "steps": steps,
                 "episodes": episodes, "out": run_dir / f"seed_{s}", "force": True, "progress": False, "curves": False}
                for s in seed_list]
    else:
        if env_id is None:
            raise AscentError("seeds=K needs an env id")
        # one line for a bad config, before any run starts
        cfg = fresh_config(algo, env_id, config=config, overrides=overrides, steps=steps, episodes=episodes,
                           target=target, device=device, preset=preset)
        at_once = _at_once(workers, len(seed_list))
        if at_once > 1 and cfg.backend == "ray":
            raise AscentError(f"backend='ray': seeds training at once ({at_once} processes) would each start a Ray "
                              "learner; run the seeds as Ray tasks with ascent sweep ALGO ENV --seeds K --backend ray, "
                              "or train them one after another (train_seeds(..., workers=1))")
        from ascent.envs.gym_adapter import env_processes_asked

        if at_once > 1 and (asked := env_processes_asked(cfg.env_workers, cfg.vector_mode)):
            raise AscentError(f"{asked}: seeds training at once ({at_once} processes) step their envs in their "
                              "own process each; set env_workers=1 and vector_mode='sync', or workers=1 to "
                              "train the seeds one after another")
        prepare_seeds_directory(run_dir, force)
        rundir.write_seeds_file(run_dir, {"algo": algo, "env_id": env_id, "seeds": seed_list})
        jobs = [{"algo": algo, "env_id": env_id, "seed": s, "steps": steps, "episodes": episodes, "target": target,
                 "out": run_dir / f"seed_{s}", "overrides": overrides, "config": config, "preset": preset,
                 "device": device,
                 "progress": False, "curves": False} for s in seed_list]
    width = _at_once(workers, len(jobs))
    start = time.perf_counter()
    results: list[dict[str, Any]] = []
    # one figure of every seed at the end, instead of one per seed. Its helper process imports
    # matplotlib and lays out a first figure (half of a figure's ~1 s) at a low priority while the
    # runs train, so only the drawing is left once they end (at nice 19 it starved, and its
    # import was left to the end; at 10 the 16-seed CartPole runs took no longer than at 0)
    drawer: CurvesDrawer | None = None
    try:
        if width == 1:
            drawer = CurvesDrawer(enabled=curves, nice=10)
            for job in jobs:
                results.append(_one({**job, "on_signal": "return"}))
                if (signum := stopping_signal(results[-1].get("stop", ""))) is not None:
                    # then the signal ends the seeds here as it would end any script
                    _continue_every_seed(run_dir)
                    signal.raise_signal(signum)
        else:
            # fork: the workers inherit the imported torch and ascent, so a run costs no second import.
            # They are daemonic: a preset's env_workers = 0 steps a seed's envs in its worker, as the
            # seeds at once fill the cores (on 2 cores beside three other runs, TRPO Ant's 20,480
            # steps took 62.7 s with env_workers = 0, 23.4 s with 1); more is refused above
            share = max(1, cpu_cores() // width)
            with multiprocessing.get_context("fork").Pool(width, initializer=_worker_start, initargs=(share,)) as pool:
                drawer = CurvesDrawer(enabled=curves, nice=10)  # after the fork, where it starts the helper: no worker holds its pipe
                # a worker's seed stopped by a signal comes back saved; the worker lives on for the pool
                for job, result in zip(jobs, pool.imap(_one, [{**job, "on_signal": "return"} for job in jobs])):
                    results.append(result)
                    if progress and "error" not in result:
                        print(f"{Path(job.get('out') or job['resume']).name}: {result['stop']}; "
                              f"{result['steps']:,} steps", file=sys.stderr)
            if any(stopping_signal(r.get("stop", "")) is not None for r in results):
                _continue_every_seed(run_dir)
        errors = [r["error"] for r in results if "error" in r]
        if errors:
            raise AscentError(f"{len(errors)} of {len(jobs)} seeds failed; the first: {errors[0]}")
        all_seeds = rundir.seed_dirs(run_dir) or []
        try:
            drawer.draw([d for d in all_seeds if (d / "episodes.csv").exists()], run_dir / "curves.png", x="steps")
        except Exception as e:  # noqa: BLE001 - a plot must never cost the runs
            print(f"warning: could not draw {run_dir / 'curves.png'}: {e}", file=sys.stderr)
    finally:
        if drawer is not None:
            drawer.close()  # (a no-op once it has drawn)
    seconds = time.perf_counter() - start
    return MultiSeedResult(run_dir, seed_list, [r["avg100"] for r in results], seconds,
                           [r["steps"] for r in results])


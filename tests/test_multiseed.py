"""Many seeds through the one training loop: each seed is the single run with that seed, every
algorithm and option works, and a multi-seed run resumes like a single one."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest
from conftest import ascent_bin
from safetensors.torch import load_file

import ascent
from ascent.multiseed import train_seeds
from ascent.report import iqm

FAST = {"num_envs": 2, "num_steps": 128, "minibatch_size": 128, "epochs": 2}


def _rows(d):
    """episodes.csv without its wall-time column."""
    return [line.split(",")[:4] for line in (d / "episodes.csv").read_text().splitlines()]


def _same_weights(a, b):
    wa, wb = load_file(str(a / "model.safetensors")), load_file(str(b / "model.safetensors"))
    return wa.keys() == wb.keys() and all(np.array_equal(wa[k].numpy(), wb[k].numpy()) for k in wa)


@pytest.mark.parametrize("algo", ["ppo", "a2c"])
def test_one_seed_of_many_is_the_single_run_bit_for_bit(algo, tmp_path):
    single = ascent.train(algo, "CartPole-v1", seed=5, steps=3000, out=tmp_path / "single", progress=False)
    multi = ascent.train(algo, "CartPole-v1", seeds=[5], steps=3000, out=tmp_path / "multi", progress=False)
    assert _rows(single.run_dir) == _rows(multi.seed_dirs[0])
    assert _same_weights(single.run_dir, multi.seed_dirs[0])
    many = train_seeds(algo, "CartPole-v1", [4, 5, 6], steps=3000, out=tmp_path / "many", progress=False, workers=2)
    assert _rows(single.run_dir) == _rows(many.seed_dirs[1]) and _same_weights(single.run_dir, many.seed_dirs[1])
    assert _rows(many.seed_dirs[0]) != _rows(many.seed_dirs[1])  # different seeds, different runs


def test_trpo_with_four_seeds_solves_cartpole(tmp_path):
    result = ascent.train("trpo", "CartPole-v1", seeds=4, steps=150_000, out=tmp_path / "trpo", progress=False)
    assert all(a is not None and a >= 475 for a in result.final_avg100), result  # each stopped at the threshold
    agent = ascent.load(result.seed_dirs[2])  # each seed is a normal, loadable run directory
    assert agent.algo == "trpo"


def test_options_the_old_batched_trainer_refused_now_work(tmp_path):
    result = train_seeds("ppo", "CartPole-v1", 2, steps=1024, out=tmp_path / "kl", progress=False, preset=None,
                         overrides={**FAST, "target_kl": 0.01, "normalize_obs": True})
    assert all((d / "model.safetensors").exists() for d in result.seed_dirs)
    images = train_seeds("ppo", "ascent/PixelCue-v0", 2, steps=512, out=tmp_path / "px", progress=False, preset=None,
                         overrides=FAST)
    assert all((d / "model.safetensors").exists() for d in images.seed_dirs)


def test_a_multi_seed_run_resumes_like_single_runs(tmp_path):
    whole = train_seeds("ppo", "CartPole-v1", 2, steps=2048, target=None, out=tmp_path / "whole", progress=False,
                        preset=None, overrides={**FAST, "checkpoint_every": 1})
    half = train_seeds("ppo", "CartPole-v1", 2, steps=1024, target=None, out=tmp_path / "half", progress=False,
                       preset=None, overrides={**FAST, "checkpoint_every": 1})
    import shutil

    shutil.rmtree(half.run_dir / "seed_1")  # as if the run had stopped before its second seed started
    resumed = ascent.train("ppo", resume=half.run_dir, seeds=2, steps=2048, out=half.run_dir, progress=False)
    assert [d.name for d in resumed.seed_dirs] == ["seed_0", "seed_1"]
    for a, b in zip(whole.seed_dirs, resumed.seed_dirs):  # seed 0 resumed, seed 1 started from the shared config
        assert _rows(a) == _rows(b) and _same_weights(a, b)


def test_force_replaces_an_earlier_multi_seed_run_and_nothing_else(tmp_path):
    out = tmp_path / "m"
    train_seeds("ppo", "CartPole-v1", [0, 1], steps=256, out=out, progress=False, preset=None, overrides=FAST)
    with pytest.raises(ascent.AscentError, match="not empty.*--force"):
        train_seeds("ppo", "CartPole-v1", [2], steps=256, out=out, progress=False, preset=None, overrides=FAST)
    (out / "seed_1" / "notes.txt").write_text("mine")
    with pytest.raises(ascent.AscentError, match="seed_1/notes.txt"):
        ascent.train("ppo", "CartPole-v1", seeds=[2], steps=256, out=out, progress=False, preset=None,
                     overrides=FAST, force=True)
    assert (out / "seed_0" / "model.safetensors").exists()  # refused: nothing removed
    (out / "seed_1" / "notes.txt").unlink()
    from ascent.rundir import RunLock

    training = RunLock(out / "seed_1")  # as a process still training that seed holds it
    with pytest.raises(ascent.AscentError, match="in use"):
        train_seeds("ppo", "CartPole-v1", [2], steps=256, out=out, progress=False, preset=None, overrides=FAST,
                    force=True)
    training.release()
    assert (out / "seed_0" / "model.safetensors").exists()
    result = ascent.train("ppo", "CartPole-v1", seeds=[2], steps=256, out=out, progress=False, preset=None,
                          overrides=FAST, force=True)
    assert sorted(p.name for p in out.iterdir()) == ["curves.png", "seed_2", "seeds.json"]
    assert result.seed_dirs == [out / "seed_2"]


def test_what_many_seeds_cannot_do_is_refused_not_dropped(tmp_path):
    with pytest.raises(ascent.AscentError, match="on_update: not with seeds=K"):
        ascent.train("ppo", "CartPole-v1", seeds=2, out=tmp_path / "a", on_update=lambda e: None)
    with pytest.raises(ascent.AscentError, match="seed=3 with a list"):
        ascent.train("ppo", "CartPole-v1", seeds=[0, 1], seed=3, out=tmp_path / "a")
    with pytest.raises(ascent.AscentError, match="backend='ray'"):
        train_seeds("ppo", "CartPole-v1", 2, out=tmp_path / "a", overrides={"backend": "ray"}, workers=2)
    assert not (tmp_path / "a").exists()
    config = tmp_path / "c.toml"
    config.write_text("algo = 'ppo'\nnum_envs = 2\nnum_steps = 64\nminibatch_size = 64\n")
    result = ascent.train("ppo", "CartPole-v1", seeds=1, steps=128, out=tmp_path / "c", config=config, progress=False,
                          curves=False)
    assert "num_steps = 64" in (result.seed_dirs[0] / "config.toml").read_text()
    assert not (tmp_path / "c" / "curves.png").exists()  # curves=False holds for the seeds' figure too


def test_bad_seed_lists_and_configs_are_one_line(tmp_path):
    with pytest.raises(ascent.AscentError, match="distinct"):
        train_seeds("ppo", "CartPole-v1", [1, 1], out=tmp_path / "a")
    with pytest.raises(ascent.AscentError, match="unknown config key"):
        train_seeds("ppo", "CartPole-v1", 2, out=tmp_path / "b", overrides={"no_such_field": 1})
    assert not (tmp_path / "b").exists()


def test_cli_seeds_then_report(tmp_path, cli_env):
    out = tmp_path / "multi"
    p = subprocess.run([ascent_bin(), "train", "a2c", "CartPole-v1", "--seeds", "3", "--steps", "4000", "--out", str(out),
                        "--quiet"], capture_output=True, text=True, env=cli_env)
    assert p.returncode == 0, p.stderr
    assert sorted(d.name for d in out.iterdir() if d.is_dir()) == ["seed_0", "seed_1", "seed_2"]
    # one figure of every seed, none per seed (drawing K of them costs a quarter of K short runs)
    assert (out / "curves.png").stat().st_size > 10_000 and not (out / "seed_0" / "curves.png").exists()
    assert f"curves of every seed: {out / 'curves.png'}" in p.stdout
    p = subprocess.run([ascent_bin(), "train", "--resume", str(out / "seed_1")], capture_output=True, text=True,
                       env=cli_env)  # a finished seed without its own figure is still finished
    assert p.returncode == 0 and "is finished" in p.stderr and not (out / "seed_1" / "curves.png").exists(), p.stderr
    p = subprocess.run([ascent_bin(), "report", str(out)], capture_output=True, text=True, env=cli_env)
    assert p.returncode == 0, p.stderr
    assert "IQM final return" in p.stdout and "| multi | CartPole-v1 | 3 |" in p.stdout
    assert (out / "report.png").exists() and (out / "report.csv").exists()
    # the run's directory stands for its seeds where one run's directory is expected
    p = subprocess.run([ascent_bin(), "plot", str(out), "-o", str(tmp_path / "all.png")], capture_output=True,
                       text=True, env=cli_env)
    assert p.returncode == 0 and (tmp_path / "all.png").stat().st_size > 10_000, p.stderr
    # eval: every seed on the same episodes, and the spread of their means
    p = subprocess.run([ascent_bin(), "eval", str(out), "--episodes", "3", "--json", "--deterministic"],
                       capture_output=True, text=True, env=cli_env)
    assert p.returncode == 0, p.stderr
    evaluated = json.loads(p.stdout)
    each = [ascent.evaluate(out / f"seed_{k}", episodes=3, deterministic=True)["mean_return"] for k in range(3)]
    assert [evaluated["runs"][f"seed_{k}"]["mean_return"] for k in range(3)] == each
    assert evaluated["seeds"] == 3 and evaluated["mean_return"] == pytest.approx(sum(each) / 3)
    assert evaluated["iqm"] == pytest.approx(iqm(np.array(each))) and evaluated["unfinished"] == []
    p = subprocess.run([ascent_bin(), "eval", str(out), "--episodes", "3"], capture_output=True, text=True,
                       env=cli_env)
    assert p.returncode == 0 and "3 seeds x 3 stochastic episodes: mean of the seeds' means" in p.stdout, p.stderr
    assert [line.split(":")[0] for line in p.stdout.splitlines()[:3]] == ["seed_0", "seed_1", "seed_2"]
    p = subprocess.run([ascent_bin(), "eval", str(out), "--video", str(tmp_path / "v")], capture_output=True,
                       text=True, env=cli_env)  # a video is of one policy
    assert p.returncode == 2 and f"multi-seed run; give one seed's run directory, e.g. {out / 'seed_0'}" in p.stderr
    # the flags a single run takes reach every seed: --seed starts the seeds' range, and --force
    # replaces the run above, its report included
    p = subprocess.run([ascent_bin(), "train", "a2c", "CartPole-v1", "--seeds", "2", "--seed", "7", "--steps", "64",
                        "--env-kwargs", "sutton_barto_reward=true", "--set", "num_envs=2", "--tensorboard",
                        "--out", str(out), "--force", "--quiet"], capture_output=True, text=True, env=cli_env)
    assert p.returncode == 0, p.stderr
    assert sorted(d.name for d in out.iterdir()) == ["curves.png", "seed_7", "seed_8", "seeds.json"]
    config = (out / "seed_8" / "config.toml").read_text()
    assert "sutton_barto_reward = true" in config and "num_envs = 2" in config and "tensorboard = true" in config
    assert any((out / "seed_8" / "tb").iterdir())
    p = subprocess.run([ascent_bin(), "train", "--resume", str(out), "--seeds", "2", "--set", "lr=1"],
                       capture_output=True, text=True, env=cli_env)
    assert p.returncode == 2 and "not overrides (--set)" in p.stderr and "Traceback" not in p.stderr, p.stderr
    p = subprocess.run([ascent_bin(), "train", "--resume", str(out), "--steps", "128"],  # no --seeds: it is one
                       capture_output=True, text=True, env=cli_env)
    assert p.returncode == 0 and "2 seeds" in p.stdout and p.stderr.count("step budget 128 reached") == 2, p.stderr


def test_seeds_finish_when_this_process_has_a_sigterm_handler_of_its_own(tmp_path):
    """Ray's driver leaves a SIGTERM handler behind, and a user's program may have one: the pool's
    workers must not inherit it, or ending the pool (SIGTERM to each idle worker) waits for ever."""
    script = ("import signal, time, ascent\n"
              "signal.signal(signal.SIGTERM, lambda *a: time.sleep(3600))\n"
              f"ascent.train('ppo', 'CartPole-v1', seeds=3, steps=512, out={str(tmp_path / 'r')!r}, progress=False, "
              "overrides={'num_envs': 2, 'num_steps': 64, 'minibatch_size': 64, 'epochs': 1})\n")
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert all((tmp_path / "r" / f"seed_{s}" / "model.safetensors").exists() for s in range(3))


def _update_threads_at_every_core(_):
    from ascent.train import update_threads

    return update_threads(ascent.make_config("ppo", "CartPole-v1", overrides={"update_threads": -1}))


def _env_processes(num_envs):
    """How many processes a pool worker's env steps in with env_workers=0 (one per core)."""
    from ascent.envs import make_env

    env = make_env("CartPole-v1", num_envs, env_workers=0)
    try:
        return env.env_workers
    finally:
        env.close()


def _env_refusal(sets):
    """The error a pool worker's env raises when it is asked for env processes of its own."""
    from ascent.envs import make_env

    try:
        make_env("CartPole-v1", 4, **sets).close()
    except ascent.AscentError as e:
        return str(e)
    return None


def test_seeds_at_once_step_their_envs_in_their_own_process(tmp_path):
    """A pool's worker may not start processes (it is daemonic), and the seeds training at once
    already fill the cores: env_workers=0 (a preset's one per core) steps a seed's envs in the
    worker itself, and asking for env processes there is one line, before any run starts."""
    import multiprocessing

    from ascent.envs.gym_adapter import cpu_cores
    from ascent.multiseed import _worker_start

    assert _env_processes(64) == min(64, cpu_cores())  # this process: one per core
    with multiprocessing.get_context("fork").Pool(2, initializer=_worker_start, initargs=(1,)) as pool:
        assert pool.map(_env_processes, [64, 64]) == [1, 1]
        assert pool.map(_update_threads_at_every_core, [0, 1]) == [1, 1]  # the worker's share, not every core
        # a resumed run or a user's own pool reaches the env without multiseed's check: one line there too
        refusals = pool.map(_env_refusal, [{"env_workers": 2}, {"vector_mode": "async"}])
    for refusal, asked in zip(refusals, ("env_workers=2: ", "vector_mode='async': ")):
        assert refusal is not None and refusal.startswith(asked) and "daemonic" in refusal and "\n" not in refusal
    result = train_seeds("ppo", "CartPole-v1", 2, steps=256, out=tmp_path / "zero", progress=False, preset=None,
                         workers=2, overrides={**FAST, "env_workers": 0, "env_backend": "gymnasium"})
    assert all((d / "model.safetensors").exists() for d in result.seed_dirs)
    for sets, words in (({"env_workers": 2}, "env_workers=2: seeds training at once (2 processes)"),
                        ({"vector_mode": "async"}, "vector_mode='async': seeds training at once")):
        with pytest.raises(ascent.AscentError, match=re.escape(words)):
            train_seeds("ppo", "CartPole-v1", 2, steps=256, out=tmp_path / "refused", progress=False, preset=None,
                        workers=2, overrides={**FAST, **sets})
        assert not (tmp_path / "refused").exists()
    one_by_one = train_seeds("ppo", "CartPole-v1", 2, steps=256, out=tmp_path / "one", progress=False, preset=None,
                             workers=1, overrides={**FAST, "env_workers": 2})  # in this process: allowed
    assert all((d / "model.safetensors").exists() for d in one_by_one.seed_dirs)

"""The Ray backend against a real local Ray cluster that these tests start and stop."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from conftest import ascent_bin

import ascent

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module", autouse=True)
def local_cluster():
    from ascent.distributed.ray_collector import init_ray

    init_ray(num_cpus=2)  # the cluster ascent starts for a user, with its worker priority
    yield
    ray.shutdown()


def test_ppo_on_ray_learns_like_local(tmp_path):
    run = ascent.train("ppo", "CartPole-v1", seed=0, steps=60_000, target=195, out=tmp_path / "r", progress=False,
                       overrides={"backend": "ray", "workers": 2})
    assert run.solved, run
    header = (tmp_path / "r" / "updates.csv").read_text().splitlines()[0]
    assert "ray/worker_restarts" in header and "loss/policy" in header  # the same run files, plus Ray's
    assert ascent.evaluate(run.run_dir, episodes=10)["mean_return"] > 150


def test_masked_and_stacked_ppo_on_ray_takes_only_allowed_actions(tmp_path):
    # the workers' envs append the mask and stack the frames as the learner's do; an action the
    # mask forbids is the env's error
    run = ascent.train("ppo", "ascent/MaskedPick-v0", seed=0, steps=8192, out=tmp_path / "r", progress=False,
                       overrides={"backend": "ray", "workers": 2, "num_envs": 4, "num_steps": 128, "frame_stack": 2})
    assert ascent.load(run.run_dir).policy.obs_dim == 2 * (2 + 6)
    assert run.steps >= 8192
    assert ascent.evaluate(run.run_dir, episodes=20, deterministic=True)["mean_return"] == 8.0


def test_workers_run_at_the_drivers_priority():
    # Ray's default nices its workers to 15: beside ordinary processes they starved, and a worker
    # restart on a busy machine took minutes
    from ascent.build import build_policy
    from ascent.config import make_config
    from ascent.distributed.ray_collector import RayCollector
    from ascent.envs import make_env

    cfg = make_config("ppo", "CartPole-v1", {"backend": "ray", "workers": 2, "num_envs": 2, "minibatch_size": 64})
    env = make_env("CartPole-v1", 1)
    collector = RayCollector(cfg, build_policy(cfg, env.obs_dim, env.action), workers=2)
    env.close()
    driver = os.getpriority(os.PRIO_PROCESS, 0)
    assert [os.getpriority(os.PRIO_PROCESS, pid) for pid in collector.pids()] == [driver, driver]
    assert "RAY_worker_niceness" not in os.environ  # the driver's own environment is left as it was
    for w in collector.workers:
        ray.kill(w)


def test_running_statistics_on_ray_are_those_one_machine_collects():
    # normalize_obs and scale_rewards: the learner merges what each worker's steps added to the
    # moments it broadcast. With one worker, its moments after every collection must be those of
    # a local collector that steps the same envs from the same seed and keeps its own moments.
    from ascent.build import build_policy
    from ascent.config import make_config
    from ascent.distributed.ray_collector import RayCollector
    from ascent.envs import make_env
    from ascent.rollout import Collector
    from ascent.seeds import derive_seed

    cfg = make_config("ppo", "CartPole-v1", {"backend": "ray", "workers": 1, "num_envs": 2, "minibatch_size": 64,
                                             "normalize_obs": True, "scale_rewards": True})
    env = make_env("CartPole-v1", 1)
    learner = build_policy(cfg, env.obs_dim, env.action)
    env.close()
    collector = RayCollector(cfg, learner, workers=1)
    seed = derive_seed(cfg.seed, "ray worker", 0)
    torch.manual_seed(seed)  # as the worker builds its env and policy
    local_env = make_env("CartPole-v1", 2, backend=cfg.env_backend, vector_mode="sync")
    local_policy = build_policy(cfg, local_env.obs_dim, local_env.action)
    local_policy.load_state_dict(learner.state_dict())
    local = Collector(local_env, local_policy, seed=seed, gamma=cfg.gamma, scale_rewards=True)
    try:
        for _ in range(3):
            remote_rollout, local_rollout = collector.collect(64), local.collect(64)
            torch.testing.assert_close(remote_rollout.obs, local_rollout.obs)
            torch.testing.assert_close(remote_rollout.rewards, local_rollout.rewards)
            for merged, own in [*zip(learner.obs_norm.moments(), local_policy.obs_norm.moments()),
                                *zip(collector.return_norm.moments(), local.scaler.norm.moments())]:
                np.testing.assert_allclose(merged, own, rtol=1e-9)
        assert float(learner.obs_norm.count) == pytest.approx(2 + 3 * 64 * 2, abs=1e-3)  # reset, then every step
    finally:
        collector.close()
        local_env.close()


def test_normalised_ppo_on_ray_learns_and_resumes(tmp_path):
    from safetensors.torch import load_file

    sets = {"backend": "ray", "workers": 2, "normalize_obs": True, "scale_rewards": True}
    ascent.train("ppo", "CartPole-v1", seed=0, steps=60_000, target=195, out=tmp_path / "n", progress=False,
                 overrides=sets, stop_at_steps=4096)
    saved = load_file(tmp_path / "n" / "checkpoint.safetensors")
    assert float(saved["scaler.count"]) > 4000  # the learner's return moments, for the resume
    run = ascent.train("ppo", resume=tmp_path / "n", progress=False)
    assert run.solved, run
    agent = ascent.load(run.run_dir)
    assert float(agent.policy.obs_norm.count) >= run.steps  # both workers' observations, merged
    assert ascent.evaluate(run.run_dir, episodes=10)["mean_return"] > 150


def episode_rows(run_dir):
    return [line.split(",")[:4] for line in (run_dir / "episodes.csv").read_text().splitlines()]


@pytest.mark.parametrize("sets", [{}, {"normalize_obs": True, "scale_rewards": True}])
def test_resume_on_ray_goes_on_with_the_workers_episodes(sets, tmp_path, capsys):
    # each worker's envs, observation, episode statistics, running returns and sampling RNG are
    # saved: a run stopped and resumed ends with the uninterrupted run's episodes and weights
    from safetensors.torch import load_file

    sets = {"backend": "ray", "workers": 2, "num_envs": 4, "num_steps": 128, "minibatch_size": 256, **sets}
    kw = {"seed": 5, "steps": 4096, "target": float("inf"), "progress": False, "overrides": sets}
    ascent.train("ppo", "CartPole-v1", out=tmp_path / "full", **kw)
    ascent.train("ppo", "CartPole-v1", out=tmp_path / "cut", stop_at_steps=2048, **kw)
    ascent.train("ppo", resume=tmp_path / "cut", progress=False)
    assert "with the exact environment state" in capsys.readouterr().err
    assert len(episode_rows(tmp_path / "full")) > 20
    assert episode_rows(tmp_path / "full") == episode_rows(tmp_path / "cut")
    full, cut = load_file(tmp_path / "full" / "model.safetensors"), load_file(tmp_path / "cut" / "model.safetensors")
    assert full.keys() == cut.keys()
    for k in full:
        assert torch.equal(full[k], cut[k]), k


def test_restarted_or_freshly_resumed_workers_do_not_replay_the_runs_first_episodes():
    from ascent.build import build_policy
    from ascent.config import make_config
    from ascent.distributed.ray_collector import RayCollector
    from ascent.envs import make_env

    cfg = make_config("ppo", "CartPole-v1", {"backend": "ray", "workers": 1, "num_envs": 2, "minibatch_size": 64})
    env = make_env("CartPole-v1", 1)
    policy = build_policy(cfg, env.obs_dim, env.action)
    env.close()

    def first_observations(load=None, kill=False):
        # one collector at a time: each worker takes one of the test cluster's two CPUs
        collector = RayCollector(cfg, policy, workers=1)
        try:
            if load is not None:
                collector.load(load, {})
            if kill:
                collector.collect(8)
                os.kill(collector.pids()[0], signal.SIGKILL)
                assert collector.restarts == 0
            obs = collector.collect(8).obs[0]
            assert collector.restarts == int(kill)
            return obs
        finally:
            collector.close()

    start = first_observations()
    assert torch.equal(first_observations(), start)  # the same seed, the same first episodes
    assert not torch.equal(first_observations(load={"seed": 12345}), start)  # envs that could not be copied
    assert not torch.equal(first_observations(kill=True), start)  # the restarted worker's new envs


@pytest.fixture
def busy_cpus():
    """Both cores kept busy by other processes, as on a loaded CI machine."""
    burners = [subprocess.Popen(["nice", "-n", "5", sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    time.sleep(0.5)
    yield
    for b in burners:
        b.kill()
        b.wait()


def test_killed_worker_comes_back_on_a_busy_machine(tmp_path, capfd, busy_cpus):
    test_killed_worker_is_restarted_and_the_run_goes_on(tmp_path, capfd, steps=12_000)
    err = capfd.readouterr().err
    assert "is lost" not in err


def test_killed_worker_is_restarted_and_the_run_goes_on(tmp_path, capfd, steps=40_000):
    from ascent.distributed import ray_collector

    pids: list[int] = []
    killed: list[int] = []
    original = ray_collector.RayCollector.__init__

    def init_and_note_pid(self, *a, **kw):
        original(self, *a, **kw)
        pids.append(self.pids()[1])

    def kill_after_first_update(event):
        # killed between updates, so the next collection meets the dead worker however fast or
        # slow this machine is (a timer could fire after a short run had already finished)
        if event.update == 1:
            os.kill(pids[0], signal.SIGKILL)
            killed.append(pids[0])
            for _ in range(200):  # until the process is gone
                try:
                    os.kill(pids[0], 0)
                except ProcessLookupError:
                    break
                time.sleep(0.01)

    ray_collector.RayCollector.__init__ = init_and_note_pid
    try:
        run = ascent.train("ppo", "CartPole-v1", seed=1, steps=steps, out=tmp_path / "k", progress=False,
                           target=float("inf"), overrides={"backend": "ray", "workers": 2},
                           on_update=kill_after_first_update)
    finally:
        ray_collector.RayCollector.__init__ = original
    assert killed and run.steps >= steps
    err = capfd.readouterr().err
    assert err.count("worker 1 died during collection") == 1, err  # one restart logged for one kill
    last = (tmp_path / "k" / "updates.csv").read_text().splitlines()[-1].split(",")
    header = (tmp_path / "k" / "updates.csv").read_text().splitlines()[0].split(",")
    assert float(last[header.index("ray/worker_restarts")]) >= 1


def test_sweep_on_ray_writes_trials_and_report(tmp_path, cli_env):
    from ascent.sweep import parse_grid, sweep

    text = sweep("a2c", "CartPole-v1", parse_grid(["lr=0.0007,0.002"]), 2, tmp_path / "s", steps=3000,
                 backend="ray")
    assert "IQM final return" in text and "lr=0.0007" in text and "lr=0.002" in text
    for combo in ("lr=0.0007", "lr=0.002"):
        for seed in (0, 1):
            assert (tmp_path / "s" / combo / f"seed_{seed}" / "model.safetensors").exists()
    assert (tmp_path / "s" / "report.png").exists()
    # no grid: one config over many seeds, each seed a Ray task
    text = sweep("a2c", "CartPole-v1", {}, 2, tmp_path / "n", steps=1000, backend="ray")
    assert "| default | CartPole-v1 | 2 |" in text
    assert all((tmp_path / "n" / "default" / f"seed_{k}" / "model.safetensors").exists() for k in (0, 1))


def test_without_ray_the_error_names_the_extra(tmp_path):
    code = ("import sys; sys.modules['ray'] = None\n"
            "from ascent.cli import main\n"
            f"sys.exit(main(['train', 'ppo', 'CartPole-v1', '--backend', 'ray', '--out', r'{tmp_path / 'x'}']))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 2 and "pip install 'ascent[ray]'" in p.stderr and "Traceback" not in p.stderr


def test_bad_worker_split_is_a_clear_error(tmp_path, cli_env):
    p = subprocess.run([ascent_bin(), "train", "ppo", "CartPole-v1", "--backend", "ray", "--workers", "3",
                        "--out", str(tmp_path / "y"), "--steps", "1000"], capture_output=True, text=True, env=cli_env)
    assert p.returncode == 2 and "does not split over 3 workers" in p.stderr


def test_tune_runs_its_trials_as_ray_tasks(tmp_path):
    """``ascent tune --backend ray``: the sampled trials run as tasks on the (local) cluster, two at
    a time on its two CPUs, and the search writes the same files as the local one."""
    pytest.importorskip("optuna")
    from ascent.tune import tune

    space = tmp_path / "space.toml"
    space.write_text("[lr]\nlow = 1e-4\nhigh = 3e-2\nlog = true\n")
    result = tune("ppo", "CartPole-v1", 3, tmp_path / "t", space=space, steps=256, backend="ray")
    trials = result["trials"]
    assert [t["trial"] for t in trials] == [0, 1, 2] and all(t["state"] == "complete" for t in trials)
    assert trials[1]["lr"] != trials[2]["lr"]  # (trial 1 starts from the defaults, as trial 0 is)
    for n in (1, 2):  # each Ray task trained in its own trial directory
        assert list((tmp_path / "t" / "trials" / f"trial_{n}").rglob("episodes.csv"))
    assert (tmp_path / "t" / "best.toml").exists() and result["best_score"] >= result["default_score"]

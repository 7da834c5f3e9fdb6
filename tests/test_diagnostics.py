"""Gradient diagnostics against the exact gradient of tabular MDPs, and during training."""

import subprocess

import pytest
import torch
from conftest import ascent_bin

import ascent
from ascent.build import build_policy
from ascent.config import make_config
from ascent.diagnostics import diagnose
from ascent.envs import make_env


@pytest.fixture(scope="module")
def trained_tabular(tmp_path_factory):
    # A briefly trained policy and critic on a horizon-3 MDP with gamma = 1 (so grad J is exact).
    out = tmp_path_factory.mktemp("diag") / "run"
    ascent.train("reinforce", "ascent/TabularMDP-5x3-v0", seed=0, steps=4000, target=float("inf"), out=out,
                 progress=False, preset=None,
                 overrides={"gamma": 1.0, "episodes_per_update": 16, "hidden_sizes": [16], "lr": 0.01})
    agent = ascent.load(out)
    return agent.policy


def _by_name(stats):
    return {s.estimator: s for s in stats}


def test_unbiased_estimators_and_variance_order(trained_tabular):
    stats = _by_name(diagnose(trained_tabular, "ascent/TabularMDP-5x3-v0", batches=60, episodes=16, gamma=1.0,
                              lams=(0.5,)))
    for name in ("full_return", "reward_to_go", "baseline"):
        assert stats[name].bias_z < 4.0, (name, stats[name])
    v = {k: stats[k].var_per_episode for k in ("baseline", "reward_to_go", "full_return")}
    assert v["baseline"] < v["reward_to_go"] < v["full_return"], v
    assert stats["baseline"].snr > stats["full_return"].snr


def test_gae_with_lambda_below_one_shows_its_bias(trained_tabular):
    # Any V(s) is a valid baseline, but GAE(lambda < 1) bootstraps from V: a wrong critic biases it.
    import copy

    policy = copy.deepcopy(trained_tabular)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        last = policy.critic[-1]
        last.weight.copy_(torch.randn(last.weight.shape, generator=g) * 3.0)
    stats = _by_name(diagnose(policy, "ascent/TabularMDP-5x3-v0", batches=200, episodes=20, gamma=1.0,
                              lams=(0.0, 0.5, 1.0)))
    assert stats["gae_0"].bias_z > 4.0, stats["gae_0"]
    assert stats["gae_0.5"].bias_z > 3.0, stats["gae_0.5"]
    assert stats["baseline"].bias_z < 4.0, stats["baseline"]
    assert stats["gae_1"].bias_z < 4.0  # lambda = 1 telescopes back to the return minus a baseline


def test_diagnosis_does_not_change_training(tmp_path):
    common = dict(seed=2, episodes=40, out=None, progress=False, target=float("inf"))
    plain = ascent.train("reinforce", "CartPole-v1", **{**common, "out": tmp_path / "plain"})
    diag = ascent.train("reinforce", "CartPole-v1", **{**common, "out": tmp_path / "diag"},
                        overrides={"diagnose_every": 2, "diagnose_batches": 3, "diagnose_episodes": 2})
    assert plain.episode_returns == diag.episode_returns
    lines = (tmp_path / "diag" / "diagnostics.csv").read_text().splitlines()
    assert lines[0].startswith("step,estimator,var_per_episode") and len(lines) > 20
    assert (tmp_path / "diag" / "diagnostics.png").exists()


def test_train_flag_diagnose_every(tmp_path, cli_env):
    out = tmp_path / "d"
    p = subprocess.run([ascent_bin(), "train", "reinforce", "CartPole-v1", "--episodes", "24", "--diagnose-every", "1",
                        "--set", "diagnose_batches=2", "--set", "diagnose_episodes=2", "--out", str(out), "--quiet"],
                       capture_output=True, text=True, env=cli_env)
    assert p.returncode == 0, p.stderr
    steps = {line.split(",")[0] for line in (out / "diagnostics.csv").read_text().splitlines()[1:]}
    assert len(steps) == 3  # 24 episodes = 3 updates of 8


def test_diagnose_cli_on_a_run_dir(tmp_path, cli_env):
    out = tmp_path / "r"
    ascent.train("ppo", "CartPole-v1", seed=0, steps=2048, out=out, progress=False)
    p = subprocess.run([ascent_bin(), "diagnose", str(out), "--batches", "3", "--episodes", "2"],
                       capture_output=True, text=True, env=cli_env)
    assert p.returncode == 0, p.stderr
    assert "reward_to_go" in p.stdout and "gae_0.95" in p.stdout
    assert (out / "diagnostics.csv").exists() and (out / "diagnostics.png").exists()


def test_diagnose_cli_trains_with_env_kwargs_and_refuses_them_for_a_run_dir(tmp_path, cli_env):
    out = tmp_path / "d"
    p = subprocess.run([ascent_bin(), "diagnose", "ppo", "ascent/MaskedPick-v0", "--steps", "512", "--points", "1",
                        "--batches", "2", "--episodes", "2", "--env-kwargs", "nvec=[4]", "--set", "num_envs=2",
                        "--set", "num_steps=128", "--out", str(out)], capture_output=True, text=True, env=cli_env)
    assert p.returncode == 0, p.stderr
    assert "nvec = [4]" in (out / "run" / "config.toml").read_text()
    p = subprocess.run([ascent_bin(), "diagnose", str(out / "run"), "--env-kwargs", "nvec=[4]"],
                       capture_output=True, text=True, env=cli_env)
    assert p.returncode == 2 and "--env-kwargs: not for the RUN_DIR form" in p.stderr and "Traceback" not in p.stderr


def test_policy_without_critic_reports_critic_free_estimators():
    torch.manual_seed(0)
    cfg = make_config("reinforce", "CartPole-v1", {"baseline": "none"}, preset=None)
    env = make_env(cfg.env_id, 1)
    policy = build_policy(cfg, env.obs_dim, env.action)
    names = {s.estimator for s in diagnose(policy, "CartPole-v1", batches=2, episodes=2)}
    assert names == {"full_return", "reward_to_go", "full_return+norm", "reward_to_go+norm"}


def test_a_run_is_diagnosed_on_the_env_it_trained_on(tmp_path):
    # env_kwargs that change the observation (4 actions, so a 6-wide row, where the default's is 8)
    # and a frame stack: before, diagnosis made the default env and the policy could not read it
    from ascent.diagnostics import run_diagnosis

    run = ascent.train("ppo", "ascent/MaskedPick-v0", steps=512, out=tmp_path / "r", progress=False,
                       env_kwargs={"nvec": [4]},
                       overrides={"num_envs": 2, "num_steps": 128, "frame_stack": 2, "diagnose_every": 1})
    assert ascent.load(run.run_dir).policy.obs_dim == 2 * (2 + 4)
    assert (tmp_path / "r" / "diagnostics.csv").exists()  # diagnose_every, inside training
    stats = run_diagnosis(run.run_dir, step=run.steps, batches=2, episodes=2, out_dir=tmp_path / "d")
    assert stats and all(torch.isfinite(torch.tensor(s.var_per_episode)) for s in stats)

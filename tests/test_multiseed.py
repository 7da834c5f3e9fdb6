"""Batched multi-seed training: independence of the seeds, learning, and the run files."""

import subprocess

import numpy as np
import pytest
import torch
from conftest import ascent_bin

import ascent
from ascent.build import build_policy
from ascent.config import make_config
from ascent.envs import make_env
from ascent.multiseed import BatchedActorCritic, _losses, train_seeds


def _singles(cfg, seeds, env):
    out = []
    for s in seeds:
        torch.manual_seed(s)
        out.append(build_policy(cfg, env.obs_dim, env.action))
    return out


def test_seed_k_starts_from_the_single_run_weights():
    cfg = make_config("ppo", "CartPole-v1", preset=None)
    env = make_env("CartPole-v1", 1)
    singles = _singles(cfg, [0, 1, 2], env)
    model = BatchedActorCritic(singles, cfg.activation)
    for k, p in enumerate(singles):
        torch.testing.assert_close(model.actor.weights[0][k], p.actor[0].weight.T)
        torch.testing.assert_close(model.critic.biases[-1][k, 0], p.critic[-1].bias)
    assert not torch.equal(model.actor.weights[0][0], model.actor.weights[0][1])
    obs = torch.randn(3, 5, 4)
    with torch.no_grad():
        for k, p in enumerate(singles):
            torch.testing.assert_close(model.value(obs)[k], p.value(obs[k]))
            torch.testing.assert_close(torch.log_softmax(model.actor(obs)[k], -1),
                                       torch.log_softmax(p.actor(obs[k]), -1))


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_one_seeds_data_changes_no_other_seeds_gradients(env_id):
    cfg = make_config("ppo", env_id, preset=None)
    env = make_env(env_id, 1)
    model = BatchedActorCritic(_singles(cfg, [0, 1, 2], env), cfg.activation)
    g = torch.Generator().manual_seed(0)
    K, B = 3, 32
    act = (torch.randint(0, 2, (K, B), generator=g) if env.action.kind == "discrete"
           else torch.randn(K, B, 1, generator=g))
    batch = {"obs": torch.randn(K, B, env.obs_dim, generator=g), "actions": act, "logp": torch.randn(K, B, generator=g) - 1,
             "adv": torch.randn(K, B, generator=g), "returns": torch.randn(K, B, generator=g),
             "values": torch.randn(K, B, generator=g)}

    def grads(b):
        model.zero_grad()
        loss, _ = _losses(model, b, cfg, 0.2)
        loss.sum().backward()
        return [p.grad.clone() for p in model.parameters()]

    base = grads(batch)
    changed = {k: v.clone() for k, v in batch.items()}
    changed["obs"][1] += 1.0
    changed["adv"][1] *= -3.0
    after = grads(changed)
    for a, b in zip(base, after):
        assert torch.equal(a[0], b[0]) and torch.equal(a[2], b[2])
    assert any(not torch.equal(a[1], b[1]) for a, b in zip(base, after))


def test_batched_seeds_learn_independently(tmp_path):
    result = train_seeds("ppo", "CartPole-v1", 4, steps=40_960, out=tmp_path / "m", progress=False,
                         overrides={"env_backend": "torch"})
    assert all(a is not None and a > 150 for a in result.final_avg100), result
    returns = [np.loadtxt(d / "episodes.csv", delimiter=",", skiprows=1)[:30, 2] for d in result.seed_dirs]
    assert len({tuple(r) for r in returns}) == 4  # different trajectories per seed
    agent = ascent.load(result.seed_dirs[2])  # each seed is a normal, loadable run directory
    assert ascent.evaluate(agent, episodes=10)["mean_return"] > 150


def test_batched_reinforce_learns(tmp_path):
    result = train_seeds("reinforce", "CartPole-v1", 3, steps=60_000, out=tmp_path / "r", progress=False)
    assert all(a is not None and a > 150 for a in result.final_avg100), result
    rows = (result.seed_dirs[0] / "episodes.csv").read_text().splitlines()
    assert rows[0] == "step,episode,return,length,time" and len(rows) > 150


def test_python_api_seeds_argument(tmp_path):
    result = ascent.train("a2c", "CartPole-v1", seeds=[3, 5], steps=800, out=tmp_path / "api", progress=False)
    assert [d.name for d in result.seed_dirs] == ["seed_3", "seed_5"]
    assert all((d / "model.safetensors").exists() for d in result.seed_dirs)


def test_unsupported_batched_settings_are_clear_errors(tmp_path):
    with pytest.raises(ascent.AscentError, match="supports reinforce, a2c and ppo"):
        train_seeds("trpo", "CartPole-v1", 2, out=tmp_path / "a")
    with pytest.raises(ascent.AscentError, match="target_kl"):
        train_seeds("ppo", "CartPole-v1", 2, out=tmp_path / "b", overrides={"target_kl": 0.01})


def test_cli_seeds_then_report(tmp_path, cli_env):
    out = tmp_path / "multi"
    p = subprocess.run([ascent_bin(), "train", "a2c", "CartPole-v1", "--seeds", "3", "--steps", "4000", "--out", str(out),
                        "--quiet"], capture_output=True, text=True, env=cli_env)
    assert p.returncode == 0, p.stderr
    assert sorted(d.name for d in out.iterdir()) == ["seed_0", "seed_1", "seed_2"]
    p = subprocess.run([ascent_bin(), "report", str(out)], capture_output=True, text=True, env=cli_env)
    assert p.returncode == 0, p.stderr
    assert "IQM final return" in p.stdout and "| multi | CartPole-v1 | 3 |" in p.stdout
    assert (out / "report.png").exists() and (out / "report.csv").exists()

"""Learning reaches stated returns on fixed seeds in seconds."""

import numpy as np

import ascent


def test_reinforce_with_baseline_solves_cartpole_to_195(tmp_path):
    run = ascent.train("reinforce", "CartPole-v1", seed=0, target=195, out=tmp_path / "r", progress=False)
    assert run.solved and run.episodes <= 400, run
    html = run._repr_html_()
    assert "<table>" in html and "CartPole-v1" in html and str(run.run_dir) in html
    fig = run.plot()
    assert len(fig.axes) >= 3


def test_reinforce_learns_continuous_target(tmp_path):
    # Observe s ~ U(-1, 1), act a, reward -(a - s)^2: random actions score about -1.33.
    run = ascent.train("reinforce", "ascent/Target1D-v0", seed=0, episodes=3000, target=-0.15,
                       out=tmp_path / "r", progress=False,
                       overrides={"episodes_per_update": 32, "lr": 0.01, "hidden_sizes": [32]})
    assert run.solved, run
    # its mean action is on the target; its sampled ones (the policy's std still ~0.4: -0.15 to
    # -0.20 over 200 episodes, by the evaluation's seed) are far above random's -1.33
    assert ascent.evaluate(run.run_dir, episodes=200, deterministic=True)["mean_return"] > -0.05
    assert ascent.evaluate(run.run_dir, episodes=200)["mean_return"] > -0.3
    agent = ascent.load(run.run_dir)
    means = agent.act(np.array([[-0.8], [0.0], [0.8]], np.float32), deterministic=True)[:, 0]
    np.testing.assert_allclose(means, [-0.8, 0.0, 0.8], atol=0.25)


def test_ppo_solves_cartpole_to_195(tmp_path):
    run = ascent.train("ppo", "CartPole-v1", seed=0, target=195, steps=60_000, out=tmp_path / "r", progress=False)
    assert run.solved, run


def test_a2c_solves_cartpole_to_195(tmp_path):
    run = ascent.train("a2c", "CartPole-v1", seed=0, target=195, steps=150_000, out=tmp_path / "r", progress=False)
    assert run.solved, run


def test_trpo_solves_cartpole_to_195(tmp_path):
    run = ascent.train("trpo", "CartPole-v1", seed=0, target=195, steps=60_000, out=tmp_path / "r", progress=False)
    assert run.solved, run


def test_ppo_learns_continuous_target(tmp_path):
    run = ascent.train("ppo", "ascent/Target1D-v0", seed=0, steps=30_000, target=-0.15, out=tmp_path / "r",
                       progress=False, overrides={"num_envs": 8, "num_steps": 64, "minibatch_size": 128,
                                                  "lr": 3e-3, "epochs": 5})
    assert run.solved, run

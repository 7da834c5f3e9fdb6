"""TensorBoard event files and deployment exports, read back with the real tools."""

import numpy as np
import pytest
import torch

import ascent
from ascent.export import export


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("eco")
    discrete = ascent.train("ppo", "CartPole-v1", seed=0, steps=4096, out=base / "cp", progress=False,
                            overrides={"tensorboard": True})
    box = ascent.train("ppo", "Pendulum-v1", seed=0, steps=4096, out=base / "pd", progress=False,
                       overrides={"normalize_obs": True, "num_steps": 1024, "minibatch_size": 256, "epochs": 2})
    return discrete.run_dir, box.run_dir


def test_tensorboard_events_have_the_csv_keys(runs):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(runs[0] / "tb"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"loss/policy", "loss/value", "policy/approx_kl", "episode/return", "train/steps_per_second"} <= tags
    header = (runs[0] / "updates.csv").read_text().splitlines()[0].split(",")
    assert {h for h in header if "/" in h} - {"rollout/avg100"} <= tags
    n_updates = len((runs[0] / "updates.csv").read_text().splitlines()) - 1
    assert len(acc.Scalars("loss/policy")) == n_updates


@pytest.mark.parametrize("which", [0, 1])
def test_onnx_actions_equal_ascents_own(runs, which, tmp_path):
    import onnxruntime as ort

    run_dir = runs[which]
    agent = ascent.load(run_dir)
    path = export(run_dir, tmp_path / "policy.onnx")
    session = ort.InferenceSession(str(path))
    rng = np.random.default_rng(0)
    obs = (rng.normal(size=(1000, agent.policy.obs_dim)) * 2).astype(np.float32)
    got = session.run(None, {"obs": obs})[0]
    want = agent.act(obs, deterministic=True)
    if which == 0:
        np.testing.assert_array_equal(got, want)
    else:
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_torchscript_and_distribution_outputs(runs, tmp_path):
    agent = ascent.load(runs[1])
    path = export(runs[1], tmp_path / "p.pt", fmt="torchscript", distribution=True)
    scripted = torch.jit.load(str(path))
    obs = torch.randn(50, 3)
    mean, log_std = scripted(obs)
    dist = agent.policy.dist(agent.policy.obs_norm.normalize(obs))
    torch.testing.assert_close(mean, dist.mean, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(log_std.exp(), dist.stddev, rtol=1e-5, atol=1e-5)


def test_export_cli(runs, tmp_path, cli_env):
    import subprocess

    from conftest import ascent_bin

    p = subprocess.run([ascent_bin(), "export", str(runs[0]), "--format", "onnx", "-o", str(tmp_path / "x.onnx")],
                       capture_output=True, text=True, env=cli_env)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "x.onnx").stat().st_size > 1000


def test_video_of_one_cartpole_episode(runs, tmp_path, cli_env):
    import subprocess

    import imageio.v3 as iio
    from conftest import ascent_bin

    p = subprocess.run([ascent_bin(), "eval", str(runs[0]), "--video", str(tmp_path / "v"), "--episodes", "1",
                        "--frames", str(tmp_path / "strip.png")], capture_output=True, text=True, env=cli_env)
    assert p.returncode == 0, p.stderr
    mp4s = sorted((tmp_path / "v").glob("*.mp4"))
    assert len(mp4s) == 1
    frames = iio.imread(mp4s[0])
    assert frames.ndim == 4 and frames.shape[0] >= 9 and frames.shape[-1] == 3
    strip = iio.imread(tmp_path / "strip.png")
    episode_steps = frames.shape[0] - 1  # the video has the reset frame and one per step
    panels = min(6, -(-episode_steps // 40))  # a frame every 40 steps, at most 6
    assert strip.shape[1] == pytest.approx(270 * panels, abs=3)  # 3 inches at 90 dpi per panel
    assert strip[..., :3].std() > 10  # rendered frames, not a blank canvas

"""MultiDiscrete and MultiBinary actions, Dict/Tuple/Discrete observations and images with a CNN:
the distributions against independent formulas, the observation layouts, learning on a tiny
env of each kind, and the trained agents through load and ONNX export."""


import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import ascent
from ascent.distributions import (
    ActionSpec,
    independent_bernoulli,
    multi_categorical,
    sample_bernoulli,
    sample_multi_categorical,
)
from ascent.envs import make_env
from ascent.envs.gym_adapter import observation_layout
from ascent.networks import ImageEncoder
from ascent.policy import ActorCritic

NVEC = (2, 3, 4)


def test_multi_categorical_is_the_product_of_its_components():
    torch.manual_seed(0)
    logits = torch.randn(5, sum(NVEC), dtype=torch.float64)
    actions = torch.stack([torch.randint(0, k, (5,)) for k in NVEC], -1)
    dist = multi_categorical(logits, NVEC)
    want_lp = torch.zeros(5, dtype=torch.float64)
    want_h = torch.zeros(5, dtype=torch.float64)
    start = 0
    for j, k in enumerate(NVEC):
        p = torch.softmax(logits[:, start:start + k], -1)
        want_lp += torch.log(p[torch.arange(5), actions[:, j]])
        want_h += -(p * p.log()).sum(-1)
        start += k
    torch.testing.assert_close(dist.log_prob(actions), want_lp)
    torch.testing.assert_close(dist.entropy(), want_h)
    assert dist.sample().shape == (5, 3) and dist.mode.shape == (5, 3)


def test_multi_categorical_sampler_has_the_right_law_and_log_prob():
    torch.manual_seed(1)
    logits = torch.randn(1, sum(NVEC)).expand(40_000, -1)
    actions, log_prob = sample_multi_categorical(logits, NVEC)
    torch.testing.assert_close(log_prob, multi_categorical(logits, NVEC).log_prob(actions))
    start = 0
    for j, k in enumerate(NVEC):
        freq = torch.bincount(actions[:, j], minlength=k).double() / len(actions)
        p = torch.softmax(logits[0, start:start + k].double(), -1)
        assert (freq - p).abs().max() < 0.015, (j, freq, p)
        start += k


def test_bernoulli_sampler_and_distribution_match_the_formula():
    torch.manual_seed(2)
    logits = torch.tensor([[-2.0, 0.0, 1.5]]).expand(40_000, -1)
    bits, log_prob = sample_bernoulli(logits)
    p = torch.sigmoid(logits)
    want = (bits * p.log() + (1 - bits) * (1 - p).log()).sum(-1)
    torch.testing.assert_close(log_prob, want)
    torch.testing.assert_close(independent_bernoulli(logits).log_prob(bits), want)
    assert (bits.mean(0) - p[0]).abs().max() < 0.015
    h = -(p * p.log() + (1 - p) * (1 - p).log()).sum(-1)
    torch.testing.assert_close(independent_bernoulli(logits).entropy(), h)


def test_action_specs_round_trip_and_size_the_actor():
    for spec, width in ((ActionSpec("multi_discrete", nvec=NVEC), 9), (ActionSpec("multi_binary", n=5), 5),
                        (ActionSpec("discrete", n=4, start=(-2,)), 4),
                        (ActionSpec("multi_discrete", nvec=NVEC, start=(1, 0, -3)), 9)):
        assert ActionSpec.from_dict(spec.to_dict()) == spec
        policy = ActorCritic(3, spec)
        assert policy.actor[-1].out_features == width
    # a model saved before ``start`` was recorded loads as starting at 0
    old = {k: v for k, v in ActionSpec("discrete", n=4).to_dict().items() if k != "start"}
    assert ActionSpec.from_dict(old) == ActionSpec("discrete", n=4)


def test_actions_shift_by_the_spaces_start_on_the_way_to_the_env():
    from ascent.envs.gym_adapter import action_spec

    choices = np.array([0, 2, 1])
    discrete = action_spec(gym.spaces.Discrete(3, start=-1))
    assert discrete.to_env(choices).tolist() == [-1, 1, 0]
    assert discrete.to_env(np.int64(2)) == 1  # one action, as Agent.act returns it
    multi = action_spec(gym.spaces.MultiDiscrete([3, 2], start=[10, -1]))
    assert multi.to_env(np.array([[0, 1], [2, 0]])).tolist() == [[10, 0], [12, -1]]
    plain = action_spec(gym.spaces.MultiDiscrete([3, 2]))
    assert plain.start == () and plain.to_env(choices) is choices
    with pytest.raises(ascent.AscentError, match="flat MultiDiscrete"):
        action_spec(gym.spaces.MultiDiscrete([[2, 2], [2, 2]]))


@pytest.mark.parametrize("env_id, kwargs", [("ascent/DictCue-v0", {"start": -1}),
                                             ("ascent/DigitMatch-v0", {"start": [5, -2]})])
def test_actions_that_start_elsewhere_than_0_learn_load_and_export(env_id, kwargs, tmp_path):
    """The env raises on an action outside its space, so training, ``Agent.act`` and the
    exported graph must each hand it the shifted values."""
    run = ascent.train("ppo", env_id, seed=0, steps=4096, out=tmp_path / "run", progress=False, env_kwargs=kwargs,
                       overrides={"num_envs": 8, "num_steps": 16, "minibatch_size": 64, "lr": 1e-3})
    assert ascent.evaluate(run.run_dir, episodes=100, seed=7)["mean_return"] >= 0.9
    agent = ascent.load(run.run_dir)
    env = gym.make(env_id, **kwargs)
    scores, flat = [], []
    for i in range(40):
        obs, _ = env.reset(seed=100 + i)
        flat.append(gym.spaces.flatten(env.observation_space, obs))
        action = agent.act(obs, deterministic=True)
        assert env.action_space.contains(action), action
        scores.append(env.step(action)[1])
    assert np.mean(scores) >= 0.9
    from ascent.export import export

    graph = torch.jit.load(str(export(run.run_dir, tmp_path / "p.pt", fmt="torchscript")))
    batch = np.stack(flat).astype(np.float32)
    np.testing.assert_array_equal(graph(torch.as_tensor(batch)).numpy(), agent.act(batch, deterministic=True))


@pytest.mark.parametrize("space, width, flatten", [
    (gym.spaces.Discrete(5), 5, True),
    (gym.spaces.Dict({"b": gym.spaces.Box(0, 1, (2, 2)), "a": gym.spaces.Discrete(3)}), 7, True),
    (gym.spaces.Tuple((gym.spaces.MultiBinary(3), gym.spaces.MultiDiscrete([2, 2]))), 7, True),
    (gym.spaces.Box(-1, 1, (3, 4), np.float32), 12, False),
])
def test_observation_layouts(space, width, flatten):
    assert observation_layout(space) == (width, None, flatten)


def test_images_are_recognised_in_both_layouts():
    hwc = observation_layout(gym.spaces.Box(0, 255, (12, 10, 3), np.uint8))
    chw = observation_layout(gym.spaces.Box(0, 255, (3, 12, 10), np.uint8))
    assert hwc == (360, {"shape": [12, 10, 3], "layout": "HWC", "scale": 255.0}, False)
    assert chw == (360, {"shape": [3, 12, 10], "layout": "CHW", "scale": 255.0}, False)
    planes = observation_layout(gym.spaces.Box(0, 1, (10, 10, 4), bool))  # MinAtar's binary planes
    assert planes == (400, {"shape": [10, 10, 4], "layout": "HWC", "scale": 1.0}, False)


def test_image_encoder_reads_pixels_the_same_in_either_layout():
    torch.manual_seed(0)
    hwc = ImageEncoder((12, 10, 3), "HWC")
    chw = ImageEncoder((3, 12, 10), "CHW")
    chw.load_state_dict(hwc.state_dict())
    img = torch.randint(0, 256, (4, 12, 10, 3)).float()
    torch.testing.assert_close(hwc(img.reshape(4, -1)), chw(img.permute(0, 3, 1, 2).reshape(4, -1)))
    big = ImageEncoder((84, 84, 1))
    assert big.features == 512 and big(torch.zeros(2, 84 * 84)).shape == (2, 512)


def test_channels_last_input_computes_the_plain_convolutions_and_their_gradients():
    """The encoder's channels-last input is a memory order, not other math: its features and
    weight gradients match the same layers applied to contiguous NCHW frames."""
    torch.manual_seed(0)
    enc = ImageEncoder((4, 44, 44), "CHW")
    frames = torch.randint(0, 256, (6, 4, 44, 44)).float()
    fast = enc(frames.reshape(6, -1))
    fast.square().sum().backward()
    fast_grads = [p.grad.clone() for p in enc.parameters()]
    enc.zero_grad()
    plain = enc.project(enc.convs(frames.contiguous() / 255.0))
    plain.square().sum().backward()
    torch.testing.assert_close(fast, plain, rtol=1e-5, atol=1e-5)
    for got, want in zip(fast_grads, (p.grad for p in enc.parameters())):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
    assert all(p.is_contiguous() for p in enc.parameters())  # the weights keep their layout


def test_image_actor_and_critic_have_disjoint_encoders():
    policy = ActorCritic(100, ActionSpec("discrete", n=2), image={"shape": [10, 10, 1], "layout": "HWC"})
    actor_ids = {id(p) for p in policy.actor_parameters()}
    assert not actor_ids & {id(p) for p in policy.critic_parameters()}
    obs = torch.randint(0, 256, (3, 100)).float()
    policy.value(obs).sum().backward()
    assert all(p.grad is None for p in policy.actor_parameters())


def test_vector_env_flattens_dict_observations_like_gymnasium():
    env = make_env("ascent/DictCue-v0", 3)
    ref = gym.make("ascent/DictCue-v0")
    obs = env.reset(seed=[5, 6, 7])
    first, _ = ref.reset(seed=5)
    np.testing.assert_allclose(obs[0].numpy(), gym.spaces.flatten(ref.observation_space, first), rtol=1e-6)
    assert obs.shape == (3, 5)
    env.close()


def test_multi_binary_actions_reach_the_env_as_bits():
    env = make_env("ascent/BitCopy-v0", 2)
    obs = env.reset(seed=0)
    step = env.step(obs.clone())  # copying the observed bits is the optimal action
    assert step.reward.tolist() == [1.0, 1.0]
    env.close()


SPACES = ["ascent/BitCopy-v0", "ascent/DigitMatch-v0", "ascent/DictCue-v0", "ascent/TupleCue-v0",
          "ascent/PixelCue-v0", "ascent/CameraCue-v0"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    base = tmp_path_factory.mktemp("spaces")
    runs = {}
    for env_id in SPACES:
        runs[env_id] = ascent.train("ppo", env_id, seed=0, steps=4096, out=base / env_id.split("/")[1],
                                    progress=False, overrides={"num_envs": 8, "num_steps": 16, "minibatch_size": 64,
                                                               "lr": 1e-3})
    return runs


@pytest.mark.parametrize("env_id", SPACES)
def test_ppo_learns_each_kind_of_space(trained, env_id):
    # A coin flip scores 0.5 on BitCopy, PixelCue and CameraCue and 1/3 on the others; solved is 1.
    result = ascent.evaluate(trained[env_id].run_dir, episodes=200, seed=123)
    assert result["mean_return"] >= 0.9, result["mean_return"]


def test_reinforce_learns_from_pixels(tmp_path):
    run = ascent.train("reinforce", "ascent/PixelCue-v0", seed=0, episodes=1500, out=tmp_path / "r", progress=False,
                       overrides={"episodes_per_update": 16, "lr": 3e-3})
    assert ascent.evaluate(run.run_dir, episodes=200, seed=1)["mean_return"] >= 0.9


def test_trpo_learns_from_pixels(tmp_path):
    """TRPO's natural gradient over a CNN: its gradients come out channels-last (the encoder's input
    layout), which the flat parameter vector must read in the parameters' own order."""
    from ascent.algos.trpo import flat

    conv = torch.nn.Conv2d(2, 3, 3)
    x = torch.randn(4, 2, 6, 6).contiguous(memory_format=torch.channels_last)
    (grad,) = torch.autograd.grad(conv(x).square().sum(), [conv.weight])
    assert not grad.is_contiguous()
    assert torch.equal(flat([grad, conv.bias]), torch.cat([grad.contiguous().view(-1), conv.bias.view(-1)]))
    run = ascent.train("trpo", "ascent/PixelCue-v0", seed=0, steps=4096, out=tmp_path / "r", progress=False,
                       overrides={"num_envs": 8, "num_steps": 64})
    assert ascent.evaluate(run.run_dir, episodes=200, seed=1)["mean_return"] >= 0.85


def test_loaded_agent_takes_dict_observations_as_the_env_gives_them(trained):
    agent = ascent.load(trained["ascent/DictCue-v0"].run_dir)
    env = gym.make("ascent/DictCue-v0")
    hits = 0
    for i in range(50):
        obs, _ = env.reset(seed=i)
        a = agent.act(obs, deterministic=True)
        flat = gym.spaces.flatten(env.observation_space, obs)
        assert a == agent.act(flat, deterministic=True)
        hits += int(a) == obs["cue"]
    assert hits == 50
    batch = agent.act([env.reset(seed=i)[0] for i in range(4)], deterministic=True)
    assert batch.shape == (4,)


def test_a_dict_of_an_image_and_a_vector_reads_the_image_with_the_cnn(trained, tmp_path):
    """SB3's MultiInputPolicy layout: the camera through the CNN, the flip bit beside its features;
    the row the env gives is the pixels then the bit, and the loaded agent and its ONNX export take
    the env's own dicts (the agent) and those rows (the export) alike."""
    import onnxruntime as ort

    from ascent.envs.multi_input import image_first_row
    from ascent.export import export

    vec = make_env("ascent/CameraCue-v0", 2)
    try:
        assert vec.obs_dim == 101 and vec.image == {"shape": [10, 10, 1], "layout": "HWC", "scale": 255.0,
                                                   "keys": ["camera"], "more": [], "extra": 1}
        rows = vec.reset(seed=0)
    finally:
        vec.close()
    env = gym.make("ascent/CameraCue-v0")
    obs, _ = env.reset(seed=0)  # the vector env's first sub-env starts from the same seed
    assert torch.equal(rows[0], torch.as_tensor(np.concatenate([obs["camera"].reshape(-1), obs["flip"]])))
    run_dir = trained["ascent/CameraCue-v0"].run_dir
    agent = ascent.load(run_dir)
    encoder = agent.policy.actor[0]
    assert isinstance(encoder, ImageEncoder) and encoder.extra == 1 and encoder.features == 128 + 1
    dicts = [env.reset(seed=i)[0] for i in range(200)]
    acts = agent.act(dicts, deterministic=True)
    flat = np.stack([image_first_row(env.observation_space, ["camera"], o) for o in dicts])
    np.testing.assert_array_equal(acts, agent.act(flat, deterministic=True))
    session = ort.InferenceSession(str(export(run_dir, tmp_path / "p.onnx")))
    np.testing.assert_array_equal(session.run(None, {"obs": flat})[0].astype(np.int64), acts.astype(np.int64))
    right = np.array([int(o["camera"].reshape(10, 10)[:, 5:].any()) for o in dicts])
    assert (acts == right ^ np.array([int(o["flip"][0]) for o in dicts])).mean() >= 0.95


def test_a_camera_dict_with_an_action_mask_keeps_the_cnn_and_the_mask(tmp_path):
    """A Dict of a camera, a vector and an ``action_mask``: pixels, vector, then the mask's columns
    (which the CNN does not read); the loaded agent takes the env's dicts, mask entry included."""
    sets = {"num_envs": 8, "num_steps": 16, "minibatch_size": 64, "lr": 1e-3, "env_kwargs": {"masked": True}}
    vec = make_env("ascent/CameraCue-v0", 2, env_kwargs={"masked": True})
    try:
        assert vec.obs_dim == 103 and vec.action.masked and vec.image is not None and vec.image["extra"] == 1
        assert (vec.reset(seed=0)[:, 101:] == 1.0).all()  # the mask after the pixels and the bit
    finally:
        vec.close()
    run = ascent.train("ppo", "ascent/CameraCue-v0", seed=0, steps=4096, out=tmp_path / "r", progress=False,
                       overrides=sets)
    agent = ascent.load(run.run_dir)
    assert isinstance(agent.policy.actor[0], ImageEncoder) and agent.policy.mask_width == 2
    env = gym.make("ascent/CameraCue-v0", masked=True)
    hits = 0.0
    for i in range(100):
        obs, _ = env.reset(seed=i)
        hits += float(env.step(agent.act(obs, deterministic=True))[1])
    assert hits >= 95


def test_two_cameras_each_get_a_cnn_and_the_policy_reads_both(tmp_path):
    """Two image entries (a head and a wrist camera): each through a CNN of its own, the rows the
    pixels of each in the Dict's key order, then the bit; the task needs both cameras and the bit."""
    space = gym.spaces.Dict({"left": gym.spaces.Box(0, 255, (8, 8, 3), np.uint8),
                             "right": gym.spaces.Box(0, 255, (3, 12, 12), np.uint8)})
    width, image, _ = observation_layout(space)
    assert width == 8 * 8 * 3 + 3 * 12 * 12 and image is not None and image["keys"] == ["left", "right"]
    assert image["more"] == [{"shape": [3, 12, 12], "layout": "CHW", "scale": 255.0}] and image["extra"] == 0
    # a Dict of one image alone (Gymnasium's AddRenderObservation's {"pixels": ...}) is an image too
    width, image, _ = observation_layout(gym.spaces.Dict({"pixels": gym.spaces.Box(0, 255, (8, 8, 3), np.uint8)}))
    assert width == 192 and image is not None and image["keys"] == ["pixels"] and image["extra"] == 0
    vec = make_env("ascent/CameraCue-v0", 1, env_kwargs={"cameras": 2})
    try:
        row = vec.reset(seed=0)[0]
    finally:
        vec.close()
    obs, _ = gym.make("ascent/CameraCue-v0", cameras=2).reset(seed=0)
    want = np.concatenate([obs["camera"].reshape(-1), obs["camera_2"].reshape(-1), obs["flip"]])
    assert torch.equal(row, torch.as_tensor(want))
    run = ascent.train("ppo", "ascent/CameraCue-v0", seed=0, steps=8192, out=tmp_path / "r", progress=False,
                       overrides={"num_envs": 8, "num_steps": 32, "minibatch_size": 64, "lr": 5e-4,
                                  "env_kwargs": {"cameras": 2}})
    encoder = ascent.load(run.run_dir).policy.actor[0]
    assert isinstance(encoder, ImageEncoder) and len(encoder.others) == 1 and encoder.features == 128 + 128 + 1
    # (0.96-0.99 over seeds 0-3; either camera left out scores at most 0.75)
    assert ascent.evaluate(run.run_dir, episodes=200, seed=123, deterministic=True)["mean_return"] >= 0.9


def test_an_image_dict_that_cannot_apply_is_one_clear_error(tmp_path):
    with pytest.raises(ascent.AscentError, match="a Dict of both; set frame_stack=0"):
        ascent.train("ppo", "ascent/CameraCue-v0", steps=64, out=tmp_path / "r", progress=False,
                     overrides={"frame_stack": 2})
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("env_id", ["ascent/DigitMatch-v0", "ascent/BitCopy-v0", "ascent/PixelCue-v0"])
def test_onnx_export_of_factorised_and_image_policies(trained, env_id, tmp_path):
    import onnxruntime as ort

    from ascent.export import export

    run_dir = trained[env_id].run_dir
    agent = ascent.load(run_dir)
    session = ort.InferenceSession(str(export(run_dir, tmp_path / "p.onnx")))
    env = gym.make(env_id)
    obs = np.stack([env.reset(seed=i)[0] for i in range(300)]).reshape(300, -1).astype(np.float32)
    got = session.run(None, {"obs": obs})[0]
    want = agent.act(obs, deterministic=True)
    assert got.shape == want.shape
    np.testing.assert_array_equal(got.astype(np.int64), want.astype(np.int64))
    space = env.action_space
    assert all(space.contains(np.asarray(a).astype(space.dtype)) for a in want[:20])


def test_many_seeds_train_every_kind_of_space(tmp_path):
    # each seed is an ordinary run, so the spaces a single run takes work with many seeds too
    result = ascent.train("ppo", "ascent/DigitMatch-v0", seeds=2, out=tmp_path / "m", steps=256, progress=False)
    assert all((d / "model.safetensors").exists() for d in result.seed_dirs)


def test_minatar_frames_are_binary_planes_for_the_policy(tmp_path):
    """MinAtar's bool 10x10xC frames reach the policy as images scaled by 1 (not 1/255), through the
    shipped preset (flattened into its MLP); a short run trains, checkpoints, reloads and evaluates."""
    pytest.importorskip("minatar")
    from ascent.envs import make_env

    env = make_env("MinAtar/Breakout-v1", 2)
    assert env.image == {"shape": [10, 10, 4], "layout": "HWC", "scale": 1.0}
    env.close()
    run = ascent.train("ppo", "MinAtar/Breakout-v1", seed=0, steps=2048, out=tmp_path / "m", progress=False,
                       overrides={"num_envs": 4, "num_steps": 256})
    agent = ascent.load(run.run_dir)
    encoder = agent.policy.actor[0]
    assert encoder.scale == 1.0 and encoder.kind == "flatten" and encoder.features == 400  # the preset's
    assert run.config.hidden_sizes == [256, 256] and run.config.gamma == 0.999  # gymnax-blines' settings
    assert ascent.evaluate(run.run_dir, episodes=3, seed=5)["mean_return"] >= 0.0
    frame, _ = gym.make("MinAtar/Breakout-v1").reset(seed=0)  # one frame in the env's own (10, 10, 4) shape
    assert np.asarray(agent.act(frame)).shape == () and agent.act(np.stack([frame, frame])).shape == (2,)
    pytest.importorskip("moviepy")
    from ascent.evaluate import record_video

    videos = record_video(agent, str(tmp_path / "video"), episodes=1)
    assert len(videos) == 1 and videos[0].endswith(".mp4") and ":" not in Path(videos[0]).name
    from moviepy import VideoFileClip

    frames = np.stack(list(VideoFileClip(videos[0]).iter_frames()))
    # MinAtar renders 10 x 10 floats in [0, 1]: the video has them as 160 x 160 uint8, not black
    assert frames.shape[1:] == (160, 160, 3) and frames.max() > 100


def test_minatar_draws_with_seaborn_loaded_at_first_use_not_at_registration():
    """minatar imports seaborn (and scipy.stats) at import time only for its frames' palette: a new
    interpreter registering the ids leaves both unloaded; the first rgb_array frame loads them and
    is seaborn's cubehelix colouring of the planes, as minatar draws it."""
    pytest.importorskip("minatar")
    pytest.importorskip("seaborn")
    code = """
import sys
import numpy as np
import gymnasium as gym
from ascent.envs.gym_adapter import check_env_id
check_env_id("MinAtar/Breakout-v1")
print("scipy.stats" in sys.modules, "seaborn" in sys.modules and hasattr(sys.modules["seaborn"], "_real"))
env = gym.make("MinAtar/Breakout-v1", render_mode="rgb_array")
env.reset(seed=0)
frame = env.render()
import seaborn
palette = np.stack([(0, 0, 0), *seaborn.color_palette("cubehelix", 4)])
planes = env.unwrapped.game.state()
print("scipy.stats" in sys.modules, np.array_equal(frame, palette[np.amax(planes * np.arange(1, 5), 2)]), frame.max() > 0)
"""
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["False", "True", "True", "True", "True"]


def test_every_minatar_game_trains_through_the_suites_preset(tmp_path):
    """The five games differ in their number of planes, which the flattened frame's width follows;
    each one gets the suite's preset (Freeway its variant of it: the entropy bonus at 0.01, no reward scaling) and
    trains, checkpoints and evaluates."""
    pytest.importorskip("minatar")
    from importlib import resources

    from ascent.config import preset_path

    suite = Path(str(resources.files("ascent") / "presets" / "ppo-minatar.toml"))
    planes = {"Breakout": 4, "SpaceInvaders": 6, "Asterix": 4, "Freeway": 7, "Seaquest": 10}
    for game, channels in planes.items():
        env_id = f"MinAtar/{game}-v1"
        own = suite.with_name("ppo-MinAtar-Freeway-v1.toml")
        assert preset_path("ppo", env_id) == (own if game == "Freeway" else suite)
        run = ascent.train("ppo", env_id, seed=0, steps=256, out=tmp_path / game, progress=False,
                           overrides={"num_envs": 2, "num_steps": 128, "minibatch_size": 64})
        assert run.config.gamma == 0.999  # the suite's preset, Freeway's two changes to it below
        assert run.config.ent_coef == (0.01 if game == "Freeway" else 0.03)
        assert run.config.scale_rewards == (game != "Freeway")
        encoder = ascent.load(run.run_dir).policy.actor[0]
        assert encoder.kind == "flatten" and encoder.features == 100 * channels, game
        assert ascent.evaluate(run.run_dir, episodes=1, seed=1)["mean_return"] >= 0.0


def test_video_frames_are_uint8_and_small_ones_are_scaled_up_by_whole_blocks():
    from ascent.evaluate import video_frame

    cells = np.zeros((10, 10, 3))
    cells[2, 3] = [1.0, 0.5, 0.0]
    frame = video_frame(cells)
    assert frame.dtype == np.uint8 and frame.shape == (160, 160, 3)
    assert (frame[32:48, 48:64] == [255, 128, 0]).all() and frame[:32].max() == 0  # one cell, one 16 x 16 block
    big = np.full((400, 600, 3), 7, dtype=np.uint8)
    assert video_frame(big) is big  # a uint8 frame of a usual size passes through untouched
    assert video_frame(np.full((200, 200, 3), 300.0)).max() == 255  # floats on 0-255 are clipped, not scaled


def test_a_namespace_without_its_package_names_the_extra(monkeypatch):
    import sys

    from ascent.envs.gym_adapter import check_env_id
    from ascent.errors import AscentError

    for name in ("minatar", "minatar.gym"):
        monkeypatch.setitem(sys.modules, name, None)  # as if not installed: importing it raises ImportError
    monkeypatch.setattr(gym, "registry", {k: v for k, v in gym.registry.items() if not k.startswith("MinAtar/")})
    with pytest.raises(AscentError, match=r"pip install 'ascent\[minatar\]'"):
        check_env_id("MinAtar/Breakout-v1")


def test_a_gymnasium_env_without_its_simulator_names_the_extra(monkeypatch, tmp_path):
    """LunarLander imports Box2D when it is made: without it, training stops in one line that
    names ascent's extra (a prebuilt wheel), not Gymnasium's hint to build box2d-py from source."""
    import sys

    from ascent.errors import AscentError

    for name in [m for m in sys.modules if m.startswith("gymnasium.envs.box2d") or m.startswith("Box2D")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "Box2D", None)  # as if not installed
    with pytest.raises(AscentError, match=r"^LunarLander-v3 needs Box2D, which is not installed: "
                                          r"pip install 'ascent\[box2d\]'$"):
        ascent.train("ppo", "LunarLander-v3", steps=64, out=tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


def test_a_shared_encoder_runs_once_for_both_networks_and_trains(tmp_path):
    """share_encoder: one CNN feeds actor and critic; evaluate_actions equals dist() and value();
    the value loss reaches the shared features; the run trains, reloads and evaluates the same."""
    policy = ActorCritic(8 * 8, ActionSpec("discrete", 3), hidden=(16,),
                         image={"shape": [8, 8, 1], "layout": "HWC", "scale": 255.0}, share_encoder=True)
    assert policy.encoder is not None and not any(isinstance(m, ImageEncoder) for m in policy.actor)
    obs = torch.randint(0, 256, (5, 64)).float()
    actions = torch.randint(0, 3, (5,))
    log_prob, entropy, value = policy.evaluate_actions(obs, actions)
    assert torch.allclose(log_prob, policy.dist(obs).log_prob(actions)) and torch.allclose(value, policy.value(obs))
    value.sum().backward()
    assert all(p.grad is not None for p in policy.encoder.parameters())
    assert len(list(policy.parameters())) == len({id(p) for p in policy.actor_parameters() + policy.critic_parameters()})
    run = ascent.train("ppo", "ascent/PixelCue-v0", seed=0, steps=4096, out=tmp_path / "s", progress=False,
                       overrides={"num_envs": 8, "num_steps": 16, "minibatch_size": 64, "lr": 1e-3,
                                  "share_encoder": True})
    assert ascent.evaluate(run.run_dir, episodes=100, seed=3)["mean_return"] >= 0.9
    assert ascent.load(run.run_dir).policy.encoder is not None


def test_a_shared_encoders_rollout_takes_its_values_from_the_collectors_own_pass():
    """With one encoder for both networks the collector keeps V(s) from the pass that sampled the
    action (no second encoding of the rollout's frames): the same actions and log-probabilities as
    ``sample`` with the same random numbers, values and bootstraps equal to one batched critic pass."""
    from ascent.rollout import Collector, add_values, value_observations

    env = make_env("ascent/PixelCue-v0", 4)
    policy = ActorCritic(env.obs_dim, env.action, hidden=(16,), image=env.image, share_encoder=True)
    obs = torch.randint(0, 256, (6, env.obs_dim)).float()
    torch.manual_seed(1)
    action, log_prob, value = policy.sample_and_value(obs)
    torch.manual_seed(1)
    assert all(torch.equal(a, b) for a, b in zip((action, log_prob), policy.sample(obs)))
    assert torch.allclose(value, policy.value(obs), atol=1e-6)
    try:
        rollout = Collector(env, policy, seed=0, gamma=0.99).collect(40)  # PixelCue's games end within 40 steps
    finally:
        env.close()
    assert rollout.collected_values is not None and bool(rollout.dones.any())
    add_values(policy, rollout)
    assert rollout.values is rollout.collected_values
    every, dones = value_observations(rollout)  # the one batched pass, as for unshared networks
    with torch.no_grad():
        v = policy.value(every)
    T, N = rollout.rewards.shape
    want_next = torch.cat([v[:T * N].reshape(T, N)[1:], v[T * N:T * N + N][None]], 0)
    want_next[dones] = v[T * N + N:]
    assert torch.allclose(rollout.values, v[:T * N].reshape(T, N), atol=1e-5)
    assert torch.allclose(rollout.next_values, want_next, atol=1e-5)


@pytest.mark.parametrize(("algo", "env_id", "message"), [("trpo", "ascent/PixelCue-v0", "trust region"),
                                                         ("ppo", "CartPole-v1", "vectors")])
def test_share_encoder_is_refused_where_it_does_not_apply(tmp_path, algo, env_id, message):
    from ascent.errors import AscentError

    with pytest.raises(AscentError, match=message):
        ascent.train(algo, env_id, steps=64, out=tmp_path / "x", progress=False, overrides={"share_encoder": True})
    assert not (tmp_path / "x").exists()


def test_a_flattened_frame_goes_straight_to_the_mlp_and_learns(tmp_path):
    """image_encoder='flatten': no convolutions; the actor's first layer reads the scaled frame's
    H*W*C values; a run trains, reloads with the same encoder and evaluates; vectors refuse it."""
    from ascent.errors import AscentError

    policy = ActorCritic(8 * 8, ActionSpec("discrete", 3), hidden=(16,),
                         image={"shape": [8, 8, 1], "layout": "HWC", "scale": 255.0}, image_encoder="flatten")
    encoder = policy.actor[0]
    assert isinstance(encoder, ImageEncoder) and list(encoder.parameters()) == [] and encoder.features == 64
    obs = torch.randint(0, 256, (5, 64)).float()
    assert torch.equal(encoder(obs), obs / 255.0)
    run = ascent.train("ppo", "ascent/PixelCue-v0", seed=0, steps=4096, out=tmp_path / "f", progress=False,
                       overrides={"num_envs": 8, "num_steps": 16, "minibatch_size": 64, "lr": 1e-3,
                                  "image_encoder": "flatten"})
    assert ascent.evaluate(run.run_dir, episodes=100, seed=3)["mean_return"] >= 0.9
    loaded = ascent.load(run.run_dir).policy.actor[0]
    assert isinstance(loaded, ImageEncoder) and loaded.kind == "flatten"
    with pytest.raises(AscentError, match="image_encoder='flatten' is for image observations"):
        ascent.train("ppo", "CartPole-v1", steps=64, out=tmp_path / "v", progress=False,
                     overrides={"image_encoder": "flatten"})
    with pytest.raises(AscentError, match="use 'cnn' or 'flatten'"):
        ascent.train("ppo", "ascent/PixelCue-v0", steps=64, out=tmp_path / "w", progress=False,
                     overrides={"image_encoder": "mlp"})
    assert not (tmp_path / "v").exists() and not (tmp_path / "w").exists()

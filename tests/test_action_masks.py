"""Action masks: a masked action has probability 0 in every distribution, sample and gradient;
the mask reaches the policy from each of the three places an env gives it; training on an env
whose illegal actions are errors takes only allowed ones and learns."""

from __future__ import annotations

import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import ascent
from ascent.distributions import MASKED_LOGIT, ActionSpec, categorical, categorical_log_prob_entropy, masked_logits
from ascent.envs import make_env
from ascent.errors import AscentError
from ascent.policy import ActorCritic

SOURCES = ["info", "method", "observation"]


def _random_masks(rows: int, n: int, gen: torch.Generator) -> torch.Tensor:
    mask = torch.rand(rows, n, generator=gen) < 0.5
    mask[torch.arange(rows), torch.randint(n, (rows,), generator=gen)] = True  # at least one allowed
    return mask.float()


def test_masked_logits_give_the_softmax_over_the_allowed_actions() -> None:
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(64, 6, generator=gen, dtype=torch.float64) * 3
    mask = _random_masks(64, 6, gen)
    dist = categorical(masked_logits(logits, mask))
    for i in range(64):  # the reference: exp(l) over the allowed entries, renormalised, in NumPy
        allowed = mask[i].numpy() > 0.5
        e = np.where(allowed, np.exp(logits[i].numpy() - logits[i].numpy()[allowed].max()), 0.0)
        p = e / e.sum()
        np.testing.assert_allclose(dist.probs[i].numpy(), p, rtol=1e-12, atol=0)
        entropy = -sum(q * math.log(q) for q in p if q > 0)
        assert dist.entropy()[i].item() == pytest.approx(entropy, rel=1e-12)
        for a in np.flatnonzero(allowed):
            assert dist.log_prob(torch.tensor(a))[i].item() == pytest.approx(math.log(p[a]), rel=1e-12)
    assert torch.isfinite(dist.entropy()).all()
    assert (dist.probs[mask < 0.5] == 0).all()  # exactly 0, not small


def test_the_masked_log_prob_gradient_is_the_analytic_one() -> None:
    # d log pi(a|s) / d l_j = [j = a] - pi(j|s) over the allowed j, and 0 for a masked j
    gen = torch.Generator().manual_seed(1)
    logits = torch.randn(32, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    mask = _random_masks(32, 5, gen)
    actions = torch.multinomial(mask, 1, generator=gen).squeeze(-1)  # an allowed action per row
    log_prob, entropy = categorical_log_prob_entropy(masked_logits(logits, mask), actions)
    (grad,) = torch.autograd.grad(log_prob.sum(), logits, retain_graph=True)
    p = torch.where(mask > 0.5, torch.softmax(logits.detach().masked_fill(mask < 0.5, -math.inf), -1), 0.0)
    expected = torch.nn.functional.one_hot(actions, 5).double() - p
    torch.testing.assert_close(grad, expected, rtol=1e-12, atol=1e-15)
    (ent_grad,) = torch.autograd.grad(entropy.sum(), logits)
    assert torch.isfinite(ent_grad).all() and (ent_grad[mask < 0.5] == 0).all()


@pytest.mark.parametrize("kind", ["discrete", "multi_discrete"])
def test_a_masked_policy_never_samples_or_chooses_a_masked_action(kind: str) -> None:
    torch.manual_seed(0)
    spec = (ActionSpec("discrete", n=4, masked=True) if kind == "discrete"
            else ActionSpec("multi_discrete", nvec=(2, 3), masked=True))
    width = spec.param_dim
    policy = ActorCritic(3 + width, spec)
    with torch.no_grad():  # the raw logits favour every action that will be masked, by far
        policy.actor[-1].bias.copy_(torch.tensor([50.0, -50.0] * width)[:width])
    mask = torch.tensor([[0.0, 1.0] * width])[:, :width].repeat(2000, 1)
    obs = torch.cat([torch.randn(2000, 3), mask], 1)
    allowed = mask > 0.5
    offsets = [0, 4] if kind == "discrete" else [0, 2, 5]

    def ok(actions: torch.Tensor) -> bool:
        a = actions.reshape(len(obs), -1)
        return all(bool(allowed[torch.arange(len(obs)), offsets[k] + a[:, k]].all()) for k in range(a.shape[1]))

    with torch.no_grad():
        assert ok(policy.sample(obs)[0])  # the collector's draw
        assert ok(policy.dist(obs).sample())
        assert ok(policy.act(obs, deterministic=True))
        assert ok(policy.act(obs))


@pytest.mark.parametrize("source", SOURCES)
@pytest.mark.parametrize("nvec", [(6,), (3, 3)])
def test_the_mask_reaches_the_policy_from_each_place_an_env_gives_it(source: str, nvec: tuple[int, ...]) -> None:
    env = make_env("ascent/MaskedPick-v0", 3, env_kwargs={"mask_in": source, "nvec": nvec})
    try:
        assert env.action.masked and env.action.mask_width == sum(nvec)
        assert env.obs_dim == 2 + sum(nvec)
        obs = env.reset(seed=0)
        for _ in range(3):
            subs = [e.unwrapped for e in env.vec.envs]  # type: ignore[attr-defined]
            expected = torch.tensor(np.stack([np.concatenate(e._mask) for e in subs]), dtype=torch.float32)
            assert torch.equal(obs[:, -sum(nvec):], expected)
            firsts = [[int(np.flatnonzero(m)[0]) for m in e._mask] for e in subs]
            actions = torch.tensor(firsts).squeeze(-1) if len(nvec) == 1 else torch.tensor(firsts)
            step = env.step(actions)
            assert torch.equal(step.reward, torch.ones(3))  # the lowest allowed action, read off the mask
            obs = step.obs
    finally:
        env.close()
    off = make_env("ascent/MaskedPick-v0", 1, env_kwargs={"mask_in": source}, action_masks=False)
    assert not off.action.masked
    off.close()


def test_gymnasiums_taxi_gives_its_mask_in_info() -> None:
    env = make_env("Taxi-v4", 2)
    try:
        assert env.action.masked and env.obs_dim == 500 + 6  # the one-hot state, then the mask
        obs = env.reset(seed=0)
        info_mask = gym.make("Taxi-v4").reset(seed=0)[1]["action_mask"]
        assert obs[0, -6:].tolist() == info_mask.tolist()
    finally:
        env.close()


@pytest.mark.parametrize("algo", ["reinforce", "a2c", "ppo", "trpo"])
def test_every_algorithm_learns_with_masks_where_an_illegal_action_is_an_error(algo: str, tmp_path: Path) -> None:
    # the masks through each way the envs are stepped: in the trainer, in a process per env
    # (async), and in a worker process for a shard of a sync vector env
    sets = {"reinforce": {}, "a2c": {"num_envs": 4, "vector_mode": "async"}, "ppo": {"num_envs": 4, "num_steps": 128},
            "trpo": {"num_envs": 2, "num_steps": 512, "env_workers": 2}}[algo]
    run = ascent.train(algo, "ascent/MaskedPick-v0", steps=8192, seed=0, out=tmp_path / "r", progress=False,
                       overrides=sets, env_kwargs={"nvec": (3, 3)} if algo == "ppo" else None)
    # the env raises on any action its mask forbids: the run finishing is the masks holding
    assert run.steps >= 8192
    result = ascent.evaluate(run.run_dir, episodes=20, deterministic=True)
    assert result["mean_return"] == 8.0  # the optimum; a uniform allowed choice averages ~4
    if algo == "ppo":  # a tuple in env_kwargs is written to config.toml as a list, and reads back
        assert "nvec = [3, 3]" in (tmp_path / "r" / "config.toml").read_text()


def test_without_masks_the_same_run_meets_the_envs_illegal_action(tmp_path: Path) -> None:
    with pytest.raises(AscentError, match=r"MaskedPick-v0 raised ValueError in step\(\).*is not allowed here"):
        ascent.train("ppo", "ascent/MaskedPick-v0", steps=2048, out=tmp_path / "r", progress=False,
                     overrides={"action_masks": False})


def test_normalising_observations_leaves_the_mask_as_the_env_gave_it(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    run = ascent.train("ppo", "ascent/MaskedPick-v0", steps=4096, out=tmp_path / "r", progress=True,
                       overrides={"num_envs": 4, "num_steps": 128, "normalize_obs": True})
    # the run says where its masks come from, and records it
    assert "action masks: ascent/MaskedPick-v0 gives them through info['action_mask']" in capsys.readouterr().err
    assert json.loads((tmp_path / "r" / "run.json").read_text())["action_masks"] == "info"
    norm = ascent.load(run.run_dir).policy.obs_norm
    assert (norm.mean[-6:] == 0).all() and (norm.var[-6:] == 1).all()
    assert (norm.mean[:2] != 0).all()  # the observation's own columns are normalised
    rows = torch.tensor([[0.3, -0.2, 1, 0, 1, 0, 0, 1]], dtype=torch.float32)
    assert torch.equal(norm.normalize(rows)[:, -6:], rows[:, -6:])


@pytest.fixture(scope="module")
def masked_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("masked") / "r"
    ascent.train("ppo", "ascent/MaskedPick-v0", steps=8192, out=out, progress=False,
                 overrides={"num_envs": 4, "num_steps": 128})
    return out


def test_a_masked_agent_acts_on_the_envs_observation_and_mask(masked_run: Path) -> None:
    agent = ascent.load(masked_run)
    env = gym.make("ascent/MaskedPick-v0")
    obs, info = env.reset(seed=0)
    for _ in range(8):
        action = agent.act(obs, deterministic=True, action_mask=info["action_mask"])
        assert action == int(np.flatnonzero(info["action_mask"])[0])
        obs, reward, terminated, _, info = env.step(action)
        assert reward == 1.0
    batch = agent.act([obs, obs], deterministic=True, action_mask=[info["action_mask"]] * 2)
    assert batch.tolist() == [int(np.flatnonzero(info["action_mask"])[0])] * 2
    with pytest.raises(AscentError, match="trained with action masks: pass the env's mask"):
        agent.act(obs)
    with pytest.raises(AscentError, match="given to act\\(\\) allows no action"):
        agent.act(obs, action_mask=np.zeros(6))
    with pytest.raises(AscentError, match="has 4 entries, and the action space needs 6"):
        agent.act(obs, action_mask=np.ones(4))
    row, _ = agent.make_env().reset(seed=0)  # the row ends in the env's own mask: a mask given replaces it
    only = np.zeros(6)
    only[5] = 1.0
    assert agent.act(row, deterministic=True, action_mask=only) == 5


def test_a_masked_export_applies_the_mask(masked_run: Path, tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime")
    import onnxruntime

    agent = ascent.load(masked_run)
    from ascent.export import export

    path = export(masked_run, tmp_path / "policy.onnx")
    session = onnxruntime.InferenceSession(str(path))
    gen = torch.Generator().manual_seed(2)
    rows = torch.cat([torch.rand(50, 2, generator=gen) * 2 - 1, _random_masks(50, 6, gen)], 1).numpy()
    (exported,) = session.run(None, {"obs": rows})
    assert exported.tolist() == agent.act(rows, deterministic=True).tolist()
    assert all(rows[i, 2 + a] == 1 for i, a in enumerate(exported))


def test_masked_values_written_as_the_masked_logit_are_finite_in_float32() -> None:
    logits = masked_logits(torch.zeros(1, 3), torch.tensor([[1.0, 0.0, 0.0]]))
    assert logits[0, 1].item() == MASKED_LOGIT
    dist = categorical(logits)
    assert dist.probs[0].tolist() == [1.0, 0.0, 0.0] and dist.entropy().item() == 0.0


def test_an_image_policy_reads_the_pixels_and_the_mask_after_them(tmp_path: Path) -> None:
    # PettingZoo's layout, {"observation"-like planes, "action_mask"}: the planes stay an image for the CNN
    kw = {"pixels": True, "mask_in": "observation"}
    run = ascent.train("ppo", "ascent/MaskedPick-v0", steps=8192, seed=0, out=tmp_path / "r", progress=False,
                       env_kwargs=kw, overrides={"num_envs": 4, "num_steps": 128})
    agent = ascent.load(run.run_dir)
    assert agent.policy.image is not None and agent.policy.image["shape"] == [10, 10, 1]
    assert agent.policy.obs_dim == 100 + 6
    assert ascent.evaluate(run.run_dir, episodes=20, deterministic=True)["mean_return"] >= 7.5  # uniform: ~2.6
    obs, _ = gym.make("ascent/MaskedPick-v0", **kw).reset(seed=0)
    chosen = agent.act(obs, deterministic=True)  # the Dict as the env gives it
    assert obs["action_mask"][chosen] == 1
    assert agent.act(obs["noise"], deterministic=True, action_mask=obs["action_mask"]) == chosen

"""Every registered accelerator is held to autograd of its algorithm's ``loss()``: over randomised
parameters and configs it gives the same gradient and metrics (the differential test); it steps
aside for what it does not declare; and its self-check drops it when ``loss()`` changes under it."""

from __future__ import annotations

import copy
import dataclasses
import json
import random
from dataclasses import dataclass, field
from typing import Any

import pytest
import torch

import ascent.kernels as kernels
from ascent import accel
from ascent.accel import Gradient, parameter_order, registered, select
from ascent.algos import ALGORITHMS, a2c, ppo
from ascent.algos.common import Batch, adam, explained_variance
from ascent.config import A2CConfig, PPOConfig, TRPOConfig, make_config
from ascent.distributions import ActionSpec, CategoricalHead
from ascent.policy import ActorCritic
from ascent.returns import gae as reference_gae
from ascent.rollout import Rollout, add_values
from ascent.train import train

B = 96
GRAD_RTOL = 1e-4  # per tensor, relative to its largest entry: float32 reassociation is ~1e-6
METRIC_RTOL = 1e-4


def _spec(kind: str, n_actions: int, nvec: tuple[int, ...] = ()) -> ActionSpec:
    if kind == "box":
        return ActionSpec("box", shape=(n_actions,), low=[-1.0] * n_actions, high=[1.0] * n_actions)
    if kind.endswith("multi"):
        return ActionSpec("multi_discrete", nvec=nvec, masked=kind == "masked_multi")
    if kind == "bits":
        return ActionSpec("multi_binary", n_actions)
    return ActionSpec("discrete", n_actions, masked=kind == "masked")


def _randomised_policy(rng: random.Random, obs_dim: int, n_actions: int, kind: str = "discrete",
                       nvec: tuple[int, ...] = ()) -> ActorCritic:
    """``kind`` "masked": a Categorical whose observations carry an action mask after ``obs_dim``
    columns of their own; "multi" ("masked_multi"): a MultiDiscrete of ``nvec``, ``n_actions``
    its sum."""
    depth = rng.randint(1, 3)
    hidden = tuple(rng.choice([8, 16, 33, 64]) for _ in range(depth))
    obs_dim += n_actions if kind.startswith("masked") else 0
    policy = ActorCritic(obs_dim, _spec(kind, n_actions, nvec), hidden=hidden,
                         activation=rng.choice(["tanh", "relu"]), log_std_init=rng.uniform(-1.0, 0.5))
    # every weight and bias away from its initial value (zero biases, a tiny output layer), as after
    # some training: a term an accelerator dropped would not vanish here
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return policy


def _randomised_config(rng: random.Random, algo: str) -> Any:
    common = {"vf_coef": rng.choice([0.0, 0.25, 0.5, 1.0]), "ent_coef": rng.choice([0.0, 0.01, 0.05]),
              "normalize_advantages": rng.random() < 0.5}
    if algo == "trpo":
        return TRPOConfig(normalize_advantages=rng.random() < 0.5, minibatch_size=B)
    if algo == "ppo":
        return PPOConfig(clip_range=rng.uniform(0.05, 0.3), clip_range_vf=rng.choice([0.0, 0.1, 0.5]),
                         anneal_clip=rng.random() < 0.3, **common)
    return A2CConfig(**common)


def _actions(policy: ActorCritic, n_actions: int, obs: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Random actions for ``obs`` [..., obs_dim]: each an allowed one where the policy is masked (a
    masked action is never sampled), whose masks this writes into ``obs``'s last columns."""
    shape = obs.shape[:-1]
    if policy.action.kind == "box":  # beyond the bounds too: the policy's own samples are not clipped
        return 1.5 * torch.randn(*shape, n_actions, generator=g)
    if policy.action.kind == "multi_binary":  # bits as the sampler gives them, float 0 / 1
        return (torch.rand(*shape, n_actions, generator=g) < 0.5).float()
    if policy.action.kind == "multi_discrete":
        nvec = policy.action.nvec
        chosen = torch.stack([torch.randint(0, n, shape, generator=g) for n in nvec], -1)
        if policy.action.masked:  # each part's own mask, its chosen action among those allowed
            parts = [(torch.rand(*shape, n, generator=g) < 0.5).float().scatter_(-1, chosen[..., k:k + 1], 1.0)
                     for k, n in enumerate(nvec)]
            obs[..., -n_actions:] = torch.cat(parts, -1)
        return chosen
    if not policy.action.masked:
        return torch.randint(0, n_actions, shape, generator=g)
    mask = (torch.rand(*shape, n_actions, generator=g) < 0.5).float()
    actions = torch.randint(0, n_actions, shape, generator=g)
    mask.scatter_(-1, actions.unsqueeze(-1), 1.0)  # at least the action taken is allowed
    obs[..., -n_actions:] = mask
    return actions


def _batch(policy: ActorCritic, n_actions: int, g: torch.Generator) -> Batch:
    obs = torch.randn(B, policy.obs_dim, generator=g)
    actions = _actions(policy, n_actions, obs, g)
    with torch.no_grad():
        log_probs, _, values = policy.evaluate_actions(obs, actions)
    assert values is not None
    old_log_probs = log_probs + 0.3 * torch.randn(B, generator=g)  # ratios leave the clip range
    old_values = values + 0.2 * torch.randn(B, generator=g)
    return Batch(obs, actions, old_log_probs, torch.randn(B, generator=g), torch.randn(B, generator=g), old_values)


def _autograd(loss_fn: Any, policy: ActorCritic, batch: Batch, cfg: Any, progress: float = 0.0
              ) -> tuple[list[torch.Tensor], dict[str, float]]:
    """The reference: gradients (in ``parameter_order``) and metrics of autograd of ``loss_fn``."""
    ref = copy.deepcopy(policy)
    loss, metrics = loss_fn(ref, batch, cfg, progress)
    loss.backward()
    # (a parameter the loss does not reach has no gradient: a zero one, as a flat buffer holds it)
    grads = [torch.zeros_like(p) if p.grad is None else p.grad for p in parameter_order(ref)]
    return grads, {k: float(v) for k, v in metrics.items()}


def _assert_close(got: list[torch.Tensor | None], want: list[torch.Tensor]) -> None:
    for g, w in zip(got, want):
        assert g is not None and w is not None
        assert torch.allclose(g, w, rtol=GRAD_RTOL, atol=GRAD_RTOL * float(w.abs().max()) + 1e-8), w.shape


ACCELERATED = [acc for acc in registered()]


def _minibatch_loss(algo: str) -> Any:
    """What the loop differentiates per minibatch: ``loss``, or TRPO's ``critic_loss``."""
    module = ALGORITHMS[algo]
    return getattr(module, "minibatch_loss", module.loss)


def test_the_compiled_steps_are_registered() -> None:
    if kernels.load() is None:
        pytest.skip("no C compiler here: nothing is registered that can run")
    assert {acc.algo for acc in ACCELERATED} >= {"ppo", "a2c", "trpo"}


def _differential_case(case: int, algo: str) -> tuple[random.Random, ActorCritic, Any, int]:
    """Case ``case`` of the differential test: (its RNG, a randomised policy, a randomised config,
    the actor's outputs). Of the first 16, every other case a diagonal Gaussian, every fourth a
    masked Categorical; from 16 to 23, MultiDiscrete policies of 2 or 3 parts, every other one
    masked; from 24 on, MultiBinary ones of 1 to 6 bits."""
    rng = random.Random(1000 * case + 7)
    torch.manual_seed(case)
    kind = "box" if case % 2 else "masked" if case % 4 == 2 else "discrete"
    nvec: tuple[int, ...] = ()
    if 16 <= case < 24:
        kind = "masked_multi" if case % 2 else "multi"
        nvec = tuple(rng.randint(2, 4) for _ in range(rng.randint(2, 3)))
    if case >= 24:
        kind = "bits"
    n_actions = sum(nvec) if nvec else rng.randint(1, 6) if kind == "bits" else rng.randint(1 if kind == "box" else 2, 5)
    policy = _randomised_policy(rng, obs_dim=rng.randint(1, 9), n_actions=n_actions, kind=kind, nvec=nvec)
    return rng, policy, _randomised_config(rng, algo), n_actions


@pytest.mark.parametrize("acc", ACCELERATED, ids=lambda a: a.name)
@pytest.mark.parametrize("case", range(28))
def test_every_accelerator_equals_autograd_of_its_loss(acc: Any, case: int) -> None:
    """The differential test: randomised heads (Categorical, MultiDiscrete, masked or not, MultiBinary, diagonal Gaussian) and their sizes,
    activations, depths, clip, value-clip, entropy and value coefficients, advantage normalisation
    and clip annealing."""
    rng, policy, cfg, n_actions = _differential_case(case, acc.algo)
    progress = rng.random()
    batch = _batch(policy, n_actions, torch.Generator().manual_seed(case))
    want, want_metrics = _autograd(_minibatch_loss(acc.algo), policy, batch, cfg, progress)
    opt = adam(parameter_order(policy), lr=1e-3)
    if acc.supports(policy, cfg) is not None:
        pytest.skip(f"{acc.name}: {acc.supports(policy, cfg)}")
    opt.zero_grad()
    metrics = acc.gradient(policy, batch, cfg, progress)
    assert metrics is not None
    _assert_close([p.grad for p in parameter_order(policy)], want)
    assert set(metrics) == set(want_metrics)
    for key, w in want_metrics.items():
        assert float(metrics[key]) == pytest.approx(w, rel=METRIC_RTOL, abs=1e-6), key


def _rollout(T: int, N: int, policy: ActorCritic, n_actions: int, g: torch.Generator) -> Rollout:
    obs = torch.randn(T, N, policy.obs_dim, generator=g)
    next_obs = torch.randn(T, N, policy.obs_dim, generator=g)
    actions = _actions(policy, n_actions, obs, g)
    next_obs[:-1] = obs[1:]
    terminated = torch.rand(T, N, generator=g) < 0.15
    truncated = (torch.rand(T, N, generator=g) < 0.1) & ~terminated
    return Rollout(obs=obs, actions=actions,
                   log_probs=torch.zeros(T, N), rewards=torch.randn(T, N, generator=g), terminated=terminated,
                   truncated=truncated, next_obs=next_obs, valid=torch.ones(T, N, dtype=torch.bool), complete=True)


@pytest.mark.parametrize("acc", [a for a in ACCELERATED if hasattr(a, "estimate_and_gradient")],
                         ids=lambda a: a.name)
@pytest.mark.parametrize("case", range(12))
def test_fused_estimate_and_gradient_equals_the_algorithm_estimate_and_autograd(acc: Any, case: int) -> None:
    rng = random.Random(case)
    torch.manual_seed(case)
    kind = "box" if case % 2 else "masked" if case % 4 == 2 else "discrete"
    n_actions, obs_dim = rng.randint(2, 4), rng.randint(1, 6)
    nvec: tuple[int, ...] = ()
    if case in (8, 9):  # MultiDiscrete, unmasked then masked
        kind, nvec = ("masked_multi" if case % 2 else "multi"), (rng.randint(2, 4), rng.randint(2, 3))
        n_actions = sum(nvec)
    elif case >= 10:  # MultiBinary
        kind = "bits"
    policy = _randomised_policy(rng, obs_dim, n_actions, kind, nvec)
    cfg = dataclasses.replace(_randomised_config(rng, acc.algo), gamma=rng.choice([0.9, 0.99]),
                              gae_lambda=rng.choice([0.0, 0.9, 1.0]))
    T, N = rng.randint(1, 7), rng.randint(1, 5)
    rollout = _rollout(T, N, policy, n_actions, torch.Generator().manual_seed(case))
    module = ALGORITHMS[acc.algo]
    ref = copy.deepcopy(policy)
    batch = module.estimate(add_values(ref, copy.copy(rollout)), cfg)
    # the estimate itself against the plain GAE of the critic's values
    with torch.no_grad():
        values = ref.value(rollout.obs.reshape(T * N, -1)).reshape(T, N)
    loss, want_metrics = module.loss(ref, batch, cfg, 0.0)
    loss.backward()
    opt = adam(parameter_order(policy), lr=1e-3)
    if acc.supports(policy, cfg) is not None:
        pytest.skip(f"{acc.name}: {acc.supports(policy, cfg)}")
    opt.zero_grad()
    got = acc.estimate_and_gradient(policy, rollout, cfg, 0.0)
    assert got is not None
    metrics, explained = got
    if T * N > 1:
        want_explained = explained_variance(values.reshape(-1), batch.returns)
        assert explained == pytest.approx(want_explained, rel=1e-4, abs=1e-5)
    _assert_close([p.grad for p in parameter_order(policy)], [p.grad for p in parameter_order(ref)])  # type: ignore[misc]
    for key, w in want_metrics.items():
        assert float(metrics[key]) == pytest.approx(float(w), rel=METRIC_RTOL, abs=1e-5), key


def test_reference_gae_is_what_the_estimate_uses() -> None:
    g = torch.Generator().manual_seed(3)
    r = _rollout(6, 3, ActorCritic(2, ActionSpec("discrete", 2)), 2, g)
    args = (r.rewards, torch.randn(6, 3, generator=g), torch.randn(6, 3, generator=g), r.terminated, r.dones)
    assert torch.equal(accel.gae(*args, 0.99, 0.95), reference_gae(*args, 0.99, 0.95))


def test_what_an_accelerator_does_not_declare_takes_autograd(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = PPOConfig()
    class OwnHead(CategoricalHead):  # a head of the user's: the kernels know only their own
        pass

    own = ActorCritic(4, ActionSpec("discrete", 2))
    own.head = OwnHead()
    adam(parameter_order(own), lr=1e-3)
    acc, reason = select("ppo", own, cfg)
    assert acc is None and "OwnHead" in reason
    unflat = ActorCritic(4, ActionSpec("discrete", 2))
    torch.optim.Adam(unflat.parameters())
    assert select("ppo", unflat, cfg)[0] is None  # not in a flat buffer
    elu = ActorCritic(4, ActionSpec("discrete", 2), activation="elu")
    adam(parameter_order(elu), lr=1e-3)
    assert select("ppo", elu, cfg)[0] is None
    wide = ActorCritic(4, ActionSpec("discrete", 2)).double()
    adam(parameter_order(wide), lr=1e-3)
    assert select("ppo", wide, cfg)[0] is None  # float64
    assert select("trpo", wide, make_config("trpo", "CartPole-v1", preset=None))[0] is None
    monkeypatch.setenv("ASCENT_KERNELS", "0")
    policy = ActorCritic(4, ActionSpec("discrete", 2))
    adam(parameter_order(policy), lr=1e-3)
    acc, reason = select("ppo", policy, cfg)
    assert acc is None and "ASCENT_KERNELS" in reason


@dataclass
class PPOWithKLPenalty(PPOConfig):
    """A config field no accelerator knows: the shape of the worked example in the docs."""

    kl_coef: float = field(default=0.0)


def test_a_config_field_the_accelerator_does_not_know_sends_the_run_to_autograd() -> None:
    if kernels.load() is None:
        pytest.skip("no C compiler here")
    policy = ActorCritic(4, ActionSpec("discrete", 2))
    adam(parameter_order(policy), lr=1e-3)
    assert select("ppo", policy, PPOConfig())[0] is not None
    acc, reason = select("ppo", policy, PPOWithKLPenalty(kl_coef=0.1))
    assert acc is None and "kl_coef" in reason


_PPO_LOSS = ppo.loss  # as written (a test below puts edited versions in its place)


def _kl_penalised_loss(policy: ActorCritic, mb: Batch, cfg: Any, progress: float = 0.0
                       ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """ppo.loss with one more term, as an edit to ppo.loss would add it (no config field changed)."""
    total, metrics = _PPO_LOSS(policy, mb, cfg, progress)
    log_probs, _, _ = policy.evaluate_actions(mb.obs, mb.actions)
    return total + 0.5 * (log_probs - mb.log_probs).square().mean(), metrics


def _self_checked(loss_fn: Any, seed: int) -> tuple[ActorCritic, PPOConfig, Any, Gradient, list[str], Batch]:
    """A randomised Categorical policy in a flat optimiser, and a self-checked Gradient of ``loss_fn``."""
    torch.manual_seed(0)
    policy = _randomised_policy(random.Random(seed), 4, 3)
    cfg = PPOConfig()
    opt = adam(parameter_order(policy), lr=1e-3)
    notices: list[str] = []
    gradient = Gradient(loss_fn, policy, cfg, accelerate=True, notice=notices.append)
    return policy, cfg, opt, gradient, notices, _batch(policy, 3, torch.Generator().manual_seed(seed))


def test_self_check_drops_an_accelerator_that_no_longer_matches_the_loss() -> None:
    if kernels.load() is None:
        pytest.skip("no C compiler here")
    policy, cfg, opt, gradient, notices, batch = _self_checked(_kl_penalised_loss, 0)
    assert gradient.accelerator is not None  # nothing in the config tells it apart
    want, _ = _autograd(_kl_penalised_loss, policy, batch, cfg)
    opt.zero_grad()
    gradient(batch, 0.0)
    assert gradient.accelerator is None and gradient.path == "autograd"
    assert len(notices) == 1 and "disagrees with autograd" in notices[0] and "continuing on autograd" in notices[0]
    assert "failed" in gradient.record()["self_check"]
    _assert_close([p.grad for p in parameter_order(policy)], want)  # the step uses the edited loss


def test_self_check_keeps_an_accelerator_that_matches() -> None:
    if kernels.load() is None:
        pytest.skip("no C compiler here")
    policy, cfg, opt, gradient, notices, batch = _self_checked(ppo.loss, 1)
    want, _ = _autograd(ppo.loss, policy, batch, cfg)
    for _ in range(2):  # the checked call, then the accelerator alone
        opt.zero_grad()
        gradient(batch, 0.0)
        _assert_close([p.grad for p in parameter_order(policy)], want)
    assert gradient.accelerator is not None and not notices
    assert gradient.record()["self_check"].startswith("passed")


@pytest.mark.parametrize("acc", ACCELERATED, ids=lambda a: a.name)
@pytest.mark.parametrize("case", range(8))
def test_the_self_check_passes_every_accelerator_on_the_differential_cases(acc: Any, case: int) -> None:
    """The self-check's tolerance against the float32 arithmetic of the randomised cases (heads,
    sizes, activations, coefficients), at the point itself and at the perturbed one: no false alarm."""
    rng, policy, cfg, n_actions = _differential_case(case, acc.algo)
    adam(parameter_order(policy), lr=1e-3)
    if acc.supports(policy, cfg) is not None:
        pytest.skip(f"{acc.name}: {acc.supports(policy, cfg)}")
    notices: list[str] = []
    gradient = Gradient(_minibatch_loss(acc.algo), policy, cfg, accelerate=True, notice=notices.append)
    assert gradient.accelerator is acc
    gradient(_batch(policy, n_actions, torch.Generator().manual_seed(case)), rng.random())
    assert not notices and gradient.record()["self_check"].startswith("passed"), notices


def _entropy_bonus_loss(policy: ActorCritic, mb: Batch, cfg: Any, progress: float = 0.0
                        ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """ppo.loss with an entropy bonus written in by hand (the preset's ent_coef stays 0)."""
    total, metrics = _PPO_LOSS(policy, mb, cfg, progress)
    _, entropy, _ = policy.evaluate_actions(mb.obs, mb.actions)
    return total - 0.01 * entropy.mean(), metrics


@pytest.mark.parametrize("edited", [_entropy_bonus_loss, _kl_penalised_loss])
def test_self_check_sees_a_term_whose_gradient_vanishes_at_a_runs_first_minibatch(
        edited: Any, tmp_path: Any, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """At a run's first minibatch the policy is its own old policy (r = 1) and nearly uniform (the
    actor's last layer starts at gain 0.01): neither an entropy bonus nor a penalty on log r has a
    gradient there, so a check at that point alone passes an edited loss. The perturbed point
    tells both apart, and the run goes on with the edited loss."""
    if kernels.load() is None:
        pytest.skip("no C compiler here")
    monkeypatch.setattr(ppo, "loss", edited)
    result = train("ppo", "CartPole-v1", steps=2048, out=tmp_path / "run", progress=False)
    record = json.loads((result.run_dir / "run.json").read_text())["gradient"]
    assert record["path"] == "autograd" and record["self_check"].startswith("failed"), record
    assert "at a perturbed point" in record["self_check"]
    assert "disagrees with autograd" in capsys.readouterr().err
    monkeypatch.undo()  # the loss as written: the same run keeps the accelerator
    result = train("ppo", "CartPole-v1", steps=2048, out=tmp_path / "plain", progress=False)
    record = json.loads((result.run_dir / "run.json").read_text())["gradient"]
    assert record["path"].startswith("compiled") and record["self_check"].startswith("passed"), record


@pytest.mark.parametrize("algo", ["ppo", "a2c", "reinforce", "trpo"])
def test_the_run_records_and_announces_its_gradient_path(algo: str, tmp_path: Any,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    result = train(algo, "CartPole-v1", steps=2048, out=tmp_path / "run", overrides={"num_envs": 2, "num_steps": 256}
                   if algo in ("ppo", "trpo") else None, progress=True, preset=None, episodes=5 if algo == "reinforce"
                   else None)
    record = json.loads((result.run_dir / "run.json").read_text())["gradient"]
    assert record["loss"] == f"ascent.algos.{algo}.{'critic_loss' if algo == 'trpo' else 'loss'}"
    err = capsys.readouterr().err
    assert "gradient: " in err
    if algo in ("ppo", "a2c", "trpo") and kernels.load() is not None:
        assert record["path"].startswith("compiled") and record["self_check"].startswith("passed")
    else:
        assert record["path"] == "autograd" and "accelerator" in record


def test_without_a_compiler_training_runs_on_autograd(monkeypatch: pytest.MonkeyPatch, tmp_path: Any) -> None:
    monkeypatch.setattr(kernels, "_loaded", None)
    monkeypatch.setattr(kernels, "_failed", False)
    monkeypatch.setenv("ASCENT_KERNEL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
    assert kernels.load() is None
    assert not list((tmp_path / "cache").glob("*"))  # no half-written library left behind
    policy = ActorCritic(4, ActionSpec("discrete", 2))
    cfg = PPOConfig(env_id="CartPole-v1", epochs=1)
    opts = ppo.make_optimizers(policy, cfg)
    gradient = Gradient(ppo.loss, policy, cfg, accelerate=True)
    assert gradient.path == "autograd"
    batch = _batch(policy, 2, torch.Generator().manual_seed(0))
    metrics = ppo.update(policy, opts, batch, cfg, progress=0.0, gradient=gradient)
    assert metrics["train/minibatch_steps"] == -(-B // cfg.minibatch_size)  # every minibatch stepped
    a2c_policy = ActorCritic(4, ActionSpec("discrete", 2))
    a2c_cfg = A2CConfig()
    out = a2c.update_from_rollout(a2c_policy, a2c.make_optimizers(a2c_policy, a2c_cfg),
                                  _rollout(5, 2, a2c_policy, 2, torch.Generator().manual_seed(0)), a2c_cfg, 0.0)
    assert set(out) >= {"loss/policy", "loss/value", "policy/entropy", "grad/norm"}


def test_an_action_out_of_range_is_refused_by_the_compiled_step() -> None:
    if kernels.load() is None:
        pytest.skip("no C compiler here")
    policy = ActorCritic(4, ActionSpec("discrete", 2))
    adam(parameter_order(policy), lr=1e-3)
    acc, _ = select("ppo", policy, PPOConfig())
    assert acc is not None
    batch = _batch(policy, 2, torch.Generator().manual_seed(0))
    batch.actions[7] = 2
    with pytest.raises(ValueError, match=r"outside \[0, 2\)"):
        acc.gradient(policy, batch, PPOConfig(), 0.0)
    multi = ActorCritic(4, ActionSpec("multi_discrete", nvec=(2, 3)))
    adam(parameter_order(multi), lr=1e-3)
    acc, _ = select("ppo", multi, PPOConfig())
    assert acc is not None
    batch = _batch(multi, 5, torch.Generator().manual_seed(0))
    batch.actions[7, 1] = 3
    with pytest.raises(ValueError, match=r"component outside \[0, n\) for a MultiDiscrete policy over nvec \[2, 3\]"):
        acc.gradient(multi, batch, PPOConfig(), 0.0)


def test_a_critic_of_its_own_widths_trains_on_autograd_and_loads(tmp_path: Any) -> None:
    """``critic_hidden_sizes`` (SB3's net_arch=dict(pi=..., vf=...)): the critic gets its own
    widths, the compiled PPO step (equal widths only) steps aside and says why, TRPO's compiled
    critic step takes it, and the loaded agent is built with the same shapes."""
    import ascent

    sets = {"critic_hidden_sizes": [96, 16], "num_envs": 2, "num_steps": 256}
    for algo in ("ppo", "trpo"):
        result = train(algo, "CartPole-v1", steps=1024, out=tmp_path / algo, overrides=sets, progress=False,
                       preset=None)
        record = json.loads((result.run_dir / "run.json").read_text())["gradient"]
        if kernels.load() is not None and algo == "ppo":
            assert record["path"] == "autograd" and "equal hidden layers" in record["accelerator"]
        elif kernels.load() is not None:
            assert record["path"].startswith("compiled value step")
        agent = ascent.load(result.run_dir)
        assert agent.policy.critic is not None
        shapes = [tuple(m.weight.shape) for m in agent.policy.critic if isinstance(m, torch.nn.Linear)]
        assert shapes == [(96, 4), (16, 96), (1, 16)]
        assert [tuple(m.weight.shape) for m in agent.policy.actor if isinstance(m, torch.nn.Linear)][0] == (64, 4)
    with pytest.raises(ascent.AscentError, match=r"critic_hidden_sizes=\[0\] must be a list of positive widths"):
        train("ppo", "CartPole-v1", steps=64, out=tmp_path / "bad", overrides={"critic_hidden_sizes": [0]}, progress=False)
    assert not (tmp_path / "bad").exists()

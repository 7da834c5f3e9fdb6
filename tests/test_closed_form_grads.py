"""The closed-form gradients PPO's update uses equal autograd through the readable definitions."""

from __future__ import annotations

import copy

import pytest
import torch

from ascent.algos import a2c, ppo
from ascent.algos.common import Batch
from ascent.config import A2CConfig, PPOConfig
from ascent.distributions import ActionSpec
from ascent.losses import (
    clipped_surrogate_loss,
    clipped_surrogate_loss_grad,
    policy_gradient_loss,
    policy_gradient_loss_grad,
    value_loss,
    value_loss_grad,
)
from ascent.policy import ActorCritic

SPECS = {
    "discrete": ActionSpec("discrete", 3),
    "box": ActionSpec("box", shape=(2,), low=[-1.0, -1.0], high=[1.0, 1.0]),
    "multi_discrete": ActionSpec("multi_discrete", nvec=(2, 3)),
    "multi_binary": ActionSpec("multi_binary", 3),
}


def _autograd(fn, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    x = x.detach().requires_grad_()
    out = fn(x)
    loss = out[0] if isinstance(out, tuple) else out
    (g,) = torch.autograd.grad(loss, x)
    return loss.detach(), g


@pytest.mark.parametrize("clip", [0.1, 0.2])
def test_clipped_surrogate_gradient(clip: float) -> None:
    gen = torch.Generator().manual_seed(0)
    old = torch.randn(400, generator=gen)
    new = old + 0.4 * torch.randn(400, generator=gen)  # ratios well beyond the clip range on both sides
    new[:20] = old[:20]  # ratio exactly 1
    new[20:30] = old[20:30] + torch.log1p(torch.tensor(clip))  # at the boundary (up to rounding)
    adv = torch.randn(400, generator=gen)
    adv[30:40] = 0.0
    loss, ratio, grad = clipped_surrogate_loss_grad(new, old, adv, clip)
    ref_loss, ref_grad = _autograd(lambda x: clipped_surrogate_loss(x, old, adv, clip), new)
    assert torch.equal(loss, ref_loss)
    assert torch.allclose(grad, ref_grad, rtol=1e-6, atol=1e-9)
    assert torch.allclose(ratio, torch.exp(new - old))
    assert (grad == 0).sum() > 40  # clipped samples were exercised


def test_policy_gradient_loss_gradient() -> None:
    gen = torch.Generator().manual_seed(5)
    log_probs, adv = torch.randn(100, generator=gen), torch.randn(100, generator=gen)
    loss, grad = policy_gradient_loss_grad(log_probs, adv)
    ref_loss, ref_grad = _autograd(lambda x: policy_gradient_loss(x, adv), log_probs)
    assert torch.allclose(loss, ref_loss) and torch.allclose(grad, ref_grad)


@pytest.mark.parametrize("clip", [0.0, 0.2])
def test_value_loss_gradient(clip: float) -> None:
    gen = torch.Generator().manual_seed(1)
    targets, old = torch.randn(300, generator=gen), torch.randn(300, generator=gen)
    values = old + 0.5 * torch.randn(300, generator=gen)
    values[:10] = old[:10]  # the clipped and unclipped errors tie
    loss, grad = value_loss_grad(values, targets, old, clip)
    ref_loss, ref_grad = _autograd(lambda v: value_loss(v, targets, old, clip), values)
    assert torch.allclose(loss, ref_loss, rtol=1e-6)
    assert torch.allclose(grad, ref_grad, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("kind", list(SPECS))
def test_evaluate_actions_vjp_equals_autograd(kind: str) -> None:
    torch.manual_seed(2)
    policy = ActorCritic(5, SPECS[kind], log_std_init=-0.3)
    ref = copy.deepcopy(policy)
    obs = torch.randn(64, 5)
    with torch.no_grad():
        actions, _ = policy.sample(obs)
    w_lp, w_ent, w_v = torch.randn(64), torch.randn(64), torch.randn(64)

    log_prob, entropy, value, backward = policy.evaluate_actions_vjp(obs, actions)
    backward(w_lp, w_ent, w_v)
    ref_lp, ref_ent, ref_v = ref.evaluate_actions(obs, actions)
    assert ref_v is not None and value is not None
    ((ref_lp * w_lp).sum() + (ref_ent * w_ent).sum() + (ref_v * w_v).sum()).backward()

    assert torch.allclose(log_prob, ref_lp.detach(), atol=1e-6)
    assert torch.allclose(entropy, ref_ent.detach(), atol=1e-6)
    assert torch.allclose(value, ref_v.detach())
    for (name, p), q in zip(policy.named_parameters(), ref.parameters()):
        assert p.grad is not None and q.grad is not None, name
        assert torch.allclose(p.grad, q.grad, rtol=1e-5, atol=1e-6), name


def test_no_entropy_or_value_term_leaves_those_gradients_out() -> None:
    torch.manual_seed(3)
    policy = ActorCritic(4, SPECS["box"])
    obs = torch.randn(32, 4)
    _, _, _, backward = policy.evaluate_actions_vjp(obs, torch.zeros(32, 2))
    backward(torch.ones(32), None, None)
    assert all(p.grad is None for p in policy.critic_parameters())
    assert all(p.grad is not None for p in policy.actor_parameters())


def _autograd_ppo_step(policy: ActorCritic, opt: torch.optim.Optimizer, batch: Batch, cfg: PPOConfig) -> None:
    adv = (batch.advantages - batch.advantages.mean()) / (batch.advantages.std() + 1e-8)
    log_probs, entropy, values = policy.evaluate_actions(batch.obs, batch.actions)
    assert values is not None
    pg, _ = clipped_surrogate_loss(log_probs, batch.log_probs, adv, cfg.clip_range)
    loss = pg + cfg.vf_coef * value_loss(values, batch.returns, batch.values, cfg.clip_range_vf) - cfg.ent_coef * entropy.mean()
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(list(policy.parameters()), cfg.max_grad_norm)
    opt.step()


def _choose_path(path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """"tensor": the stacked tensor code; "kernel": the compiled minibatch gradient (ascent.kernels)."""
    if path == "tensor":
        monkeypatch.setenv("ASCENT_KERNELS", "0")


def _tolerance(path: str, lr: float) -> float:
    # Adam and RMSprop divide by the gradient's own scale, so a float-rounding difference in a
    # near-zero gradient moves its parameter by a visible fraction of lr: the kernel rounds
    # differently from autograd (its sums run in double), the tensor code almost bitwise the same.
    return 1e-6 if path == "tensor" else 1e-2 * lr


PATHS = [("discrete", "tensor"), ("discrete", "kernel"), ("box", "tensor")]


@pytest.mark.parametrize(("kind", "path"), PATHS)
def test_ppo_update_equals_autograd_ppo(kind: str, path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    _choose_path(path, monkeypatch)
    torch.manual_seed(4)
    policy = ActorCritic(4, SPECS[kind])
    ref, start = copy.deepcopy(policy), copy.deepcopy(policy)
    cfg = PPOConfig(env_id="CartPole-v1", epochs=3, minibatch_size=10_000, ent_coef=0.01, clip_range_vf=0.3,
                    anneal_lr=False, anneal_clip=False)
    obs = torch.randn(256, 4)
    with torch.no_grad():
        actions, old_log_probs = policy.sample(obs)
        # a perturbed policy collected the data, so ratios leave the clip range
        old_log_probs = old_log_probs + 0.3 * torch.randn(256)
    batch = Batch(obs, actions, old_log_probs, torch.randn(256), torch.randn(256), torch.randn(256))
    opts = ppo.make_optimizers(policy, cfg)
    assert (policy.step_kernel() is not None) == (path == "kernel")
    ppo.update(policy, opts, batch, cfg, progress=0.0)
    ref_opt = torch.optim.Adam(ref.parameters(), lr=cfg.lr, eps=1e-5, fused=True)
    for _ in range(cfg.epochs):
        _autograd_ppo_step(ref, ref_opt, batch, cfg)
    for (name, p), q in zip(policy.named_parameters(), ref.parameters()):
        assert torch.allclose(p, q, rtol=1e-5, atol=_tolerance(path, cfg.lr)), name
    moved = max(float((p - q).detach().abs().max()) for p, q in zip(policy.parameters(), start.parameters()))
    assert moved > 2 * cfg.lr  # the update did move the policy, so the equality says something


@pytest.mark.parametrize(("kind", "path"), PATHS)
def test_a2c_update_equals_autograd_a2c(kind: str, path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    _choose_path(path, monkeypatch)
    torch.manual_seed(6)
    policy = ActorCritic(4, SPECS[kind])
    ref, start = copy.deepcopy(policy), copy.deepcopy(policy)
    cfg = A2CConfig(env_id="CartPole-v1", ent_coef=0.01, lr=1e-2)
    obs = torch.randn(40, 4)
    with torch.no_grad():
        actions, log_probs = policy.sample(obs)
    batch = Batch(obs, actions, log_probs, torch.randn(40), torch.randn(40), torch.randn(40))
    opts = a2c.make_optimizers(policy, cfg)
    assert (policy.step_kernel() is not None) == (path == "kernel")
    metrics = a2c.update(policy, opts, batch, cfg, progress=0.0)
    ref_opt = torch.optim.RMSprop(ref.parameters(), lr=cfg.lr, alpha=0.99, eps=1e-5)
    lp, ent, v = ref.evaluate_actions(obs, actions)
    assert v is not None
    loss = policy_gradient_loss(lp, batch.advantages) + cfg.vf_coef * value_loss(v, batch.returns) - cfg.ent_coef * ent.mean()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(list(ref.parameters()), cfg.max_grad_norm)
    ref_opt.step()
    assert metrics["loss/total"] == pytest.approx(float(loss), rel=1e-5)
    for (name, p), q in zip(policy.named_parameters(), ref.parameters()):
        assert torch.allclose(p, q, rtol=1e-5, atol=_tolerance(path, cfg.lr)), name
    assert max(float((p - q).detach().abs().max()) for p, q in zip(policy.parameters(), start.parameters())) > cfg.lr

"""The flat-buffer optimisers step exactly as torch's, survive rebinding and round-trip their state."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn
from torch.nn.utils import vector_to_parameters

from ascent.distributions import ActionSpec
from ascent.optim import FlatAdam, FlatRMSprop, clip_and_step, clip_grads
from ascent.policy import ActorCritic


def _pair(seed: int = 0) -> tuple[ActorCritic, ActorCritic]:
    torch.manual_seed(seed)
    a = ActorCritic(4, ActionSpec("box", shape=(2,), low=[-1.0, -1.0], high=[1.0, 1.0]))
    return a, copy.deepcopy(a)


def _loss(policy: ActorCritic, x: torch.Tensor) -> torch.Tensor:
    log_prob, entropy, value = policy.evaluate_actions(x, torch.tanh(x[:, :2]))
    assert value is not None
    return -(log_prob * x[:, 3]).mean() + (value - x[:, 2]).pow(2).mean() - 0.01 * entropy.mean()


def _train(policy: ActorCritic, opt: torch.optim.Optimizer, steps: int, max_norm: float = 0.0) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(1)
    norms = []
    for _ in range(steps):
        x = torch.randn(64, 4, generator=gen)
        opt.zero_grad(set_to_none=True)
        _loss(policy, x).backward()
        norms.append(clip_grads(opt, max_norm))
        opt.step()
    return norms


def _max_diff(a: nn.Module, b: nn.Module) -> float:
    return max(float((p - q).detach().abs().max()) for p, q in zip(a.parameters(), b.parameters()))


@pytest.mark.parametrize("path", ["tensor", "kernel"])
def test_flat_adam_steps_exactly_as_torch_fused_adam(path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    if path == "tensor":
        monkeypatch.setenv("ASCENT_KERNELS", "0")
    ours, ref = _pair()
    opt = FlatAdam(ours.parameters(), lr=3e-3, eps=1e-5)
    assert (opt._kernels is not None) == (path == "kernel")
    _train(ours, opt, 20)
    _train(ref, torch.optim.Adam(ref.parameters(), lr=3e-3, eps=1e-5, fused=True), 20)
    # torch's kernel (or the compiled pass, the same arithmetic): one long tensor takes the vector
    # path where short ones take the scalar tail, so equal to the last bit or two
    assert _max_diff(ours, ref) < 1e-6


@pytest.mark.parametrize("path", ["tensor", "kernel"])
def test_flat_rmsprop_steps_exactly_as_torch_rmsprop(path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    if path == "tensor":
        monkeypatch.setenv("ASCENT_KERNELS", "0")
    ours, ref = _pair()
    opt = FlatRMSprop(ours.parameters(), lr=7e-4, alpha=0.99, eps=1e-5)
    assert (opt._kernels is not None) == (path == "kernel")
    _train(ours, opt, 20)
    _train(ref, torch.optim.RMSprop(ref.parameters(), lr=7e-4, alpha=0.99, eps=1e-5), 20)
    # torch's ops, in torch's order: the last bit. The compiled pass does the same arithmetic, but
    # where torch's build fuses a multiply-add the rounding differs in the last bit of a step.
    assert _max_diff(ours, ref) <= (0.0 if path == "tensor" else 1e-6)


def test_clipping_matches_clip_grad_norm() -> None:
    ours, ref = _pair()
    ours_norms = _train(ours, FlatAdam(ours.parameters(), lr=1e-3), 10, max_norm=0.5)
    ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-3, fused=True)
    gen = torch.Generator().manual_seed(1)
    ref_norms = []
    for _ in range(10):
        x = torch.randn(64, 4, generator=gen)
        ref_opt.zero_grad()
        _loss(ref, x).backward()
        ref_norms.append(nn.utils.clip_grad_norm_(list(ref.parameters()), 0.5))
        ref_opt.step()
    # the norm is one reduction here and a norm of per-tensor norms there: equal up to rounding
    assert torch.allclose(torch.stack(ours_norms), torch.stack(ref_norms), rtol=1e-5)
    assert max(float(n) for n in ref_norms) > 0.5  # the clipping was exercised
    assert _max_diff(ours, ref) < 1e-5


def test_parameters_and_gradients_are_views_of_one_buffer() -> None:
    policy, _ = _pair()
    opt = FlatAdam(policy.parameters())
    _train(policy, opt, 2)
    offset = 0
    for p in policy.parameters():
        assert p.data_ptr() == opt.flat.data_ptr() + offset * opt.flat.element_size()
        assert p.grad is not None and p.grad.data_ptr() == opt.flat_grad.data_ptr() + offset * opt.flat.element_size()
        offset += p.numel()
    assert offset == opt.flat.numel()


def test_rebinding_from_outside_is_repaired() -> None:
    ours, ref = _pair()
    opt = FlatAdam(ours.parameters(), lr=1e-2)
    ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-2, fused=True)
    _train(ours, opt, 3)
    _train(ref, ref_opt, 3)
    # a new value written by vector_to_parameters (it rebinds .data), and gradients set to None
    new = torch.nn.utils.parameters_to_vector(ref.parameters()).detach() * 0.5
    vector_to_parameters(new.clone(), ours.parameters())
    vector_to_parameters(new.clone(), ref.parameters())
    ours.zero_grad(set_to_none=True)
    _train(ours, opt, 3)
    _train(ref, ref_opt, 3)
    assert _max_diff(ours, ref) < 1e-6
    assert next(ours.parameters()).data_ptr() == opt.flat.data_ptr()


def test_state_dict_round_trip_resumes_exactly() -> None:
    a, _ = _pair()
    opt_a = FlatAdam(a.parameters(), lr=1e-2)
    _train(a, opt_a, 4)
    b = copy.deepcopy(a)
    opt_b = FlatAdam(b.parameters(), lr=1e-2)
    opt_b.load_state_dict(copy.deepcopy(opt_a.state_dict()))
    _train(a, opt_a, 4)
    _train(b, opt_b, 4)
    assert _max_diff(a, b) == 0.0


def test_mixed_dtypes_are_refused() -> None:
    params = [nn.Parameter(torch.zeros(3)), nn.Parameter(torch.zeros(3, dtype=torch.float64))]
    with pytest.raises(ValueError, match="one floating dtype"):
        FlatAdam(params)


def test_per_parameter_state_is_refused_in_one_line() -> None:
    policy, ref = _pair()
    ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-2)
    _train(ref, ref_opt, 1)
    with pytest.raises(ValueError, match="per parameter, not one flat buffer"):
        FlatAdam(policy.parameters()).load_state_dict(ref_opt.state_dict())


def test_step_hooks_run_around_the_flat_step() -> None:
    policy, _ = _pair()
    opt = FlatAdam(policy.parameters(), lr=1e-2)
    seen: list[str] = []
    opt.register_step_pre_hook(lambda o, args, kwargs: seen.append("pre"))
    opt.register_step_post_hook(lambda o, args, kwargs: seen.append("post"))
    _train(policy, opt, 2)
    assert seen == ["pre", "post", "pre", "post"]


@pytest.mark.parametrize("path", ["flat tensor", "flat kernel", "torch"])
def test_clip_and_step_equals_clip_grads_then_step(path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    if path == "flat tensor":
        monkeypatch.setenv("ASCENT_KERNELS", "0")
    ours, ref = _pair()

    def make(policy: ActorCritic) -> torch.optim.Optimizer:
        if path == "torch":
            return torch.optim.RMSprop(policy.parameters(), lr=1e-2, eps=1e-5)
        return FlatRMSprop(policy.parameters(), lr=1e-2, eps=1e-5)

    opt, ref_opt = make(ours), make(ref)
    seen: list[str] = []
    opt.register_step_pre_hook(lambda o, args, kwargs: seen.append("pre"))
    opt.register_step_post_hook(lambda o, args, kwargs: seen.append("post"))
    ref_norms = _train(ref, ref_opt, 6, max_norm=0.5)
    gen = torch.Generator().manual_seed(1)
    norms = []
    for step in range(6):
        x = torch.randn(64, 4, generator=gen)
        opt.zero_grad(set_to_none=True)
        _loss(ours, x).backward()
        if step == 3:  # rebound after zero_grad: the step still reaches the parameters
            vector_to_parameters(torch.nn.utils.parameters_to_vector(ours.parameters()).detach().clone(),
                                 ours.parameters())
        norms.append(float(clip_and_step(opt, 0.5)))
    assert norms == pytest.approx([float(n) for n in ref_norms], rel=1e-6)
    assert max(norms) > 0.5  # the clipping was exercised
    assert _max_diff(ours, ref) < 1e-6
    assert seen == ["pre", "post"] * 6

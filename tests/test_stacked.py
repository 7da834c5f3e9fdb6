"""The stacked actor-critic (hand-written forward and backward) equals autograd of the modules."""

from __future__ import annotations

import copy
import pickle

import pytest
import torch
from torch.nn.utils import vector_to_parameters

from ascent.algos import ppo
from ascent.algos.common import adam
from ascent.config import PPOConfig
from ascent.distributions import ActionSpec
from ascent.optim import FlatAdam
from ascent.policy import ActorCritic
from ascent.stacked import stacked_layer_order, stacked_view

SPECS = {
    "discrete": ActionSpec("discrete", 3),
    "box": ActionSpec("box", shape=(2,), low=[-1.0, -1.0], high=[1.0, 1.0]),
    "multi_discrete": ActionSpec("multi_discrete", nvec=(2, 3)),
    "multi_binary": ActionSpec("multi_binary", 3),
}


def _weighted_backward_reference(ref: ActorCritic, obs: torch.Tensor, actions: torch.Tensor,
                                 w: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, ...]:
    lp, ent, v = ref.evaluate_actions(obs, actions)
    assert v is not None
    ((lp * w[0]).sum() + (ent * w[1]).sum() + (v * w[2]).sum()).backward()
    return lp.detach(), ent.detach(), v.detach()


@pytest.mark.parametrize("kind", list(SPECS))
@pytest.mark.parametrize("activation,hidden", [("tanh", (64, 64)), ("relu", (32,)), ("tanh", (16, 8, 4))])
def test_stacked_pass_equals_autograd(kind: str, activation: str, hidden: tuple[int, ...]) -> None:
    torch.manual_seed(7)
    policy = ActorCritic(5, SPECS[kind], hidden=hidden, activation=activation, log_std_init=-0.2)
    ref = copy.deepcopy(policy)
    opt = adam(policy.stacked_parameters(), lr=1e-3)
    assert policy._stacked_networks() is not None  # the hand-written path is the one under test
    obs = torch.randn(48, 5)
    with torch.no_grad():
        actions, _ = policy.sample(obs)
    w = (torch.randn(48), torch.randn(48), torch.randn(48))

    # gradients accumulate into what is there, as backward() does
    opt.flat_grad.fill_(0.5)
    for q in ref.parameters():
        q.grad = torch.full_like(q, 0.5)
    log_prob, entropy, value, backward = policy.evaluate_actions_vjp(obs, actions)
    backward(*w)
    ref_lp, ref_ent, ref_v = _weighted_backward_reference(ref, obs, actions, w)

    assert value is not None
    assert torch.allclose(log_prob, ref_lp, atol=1e-6)
    assert torch.allclose(entropy, ref_ent, atol=1e-6)
    assert torch.allclose(value, ref_v, atol=1e-6)
    for (name, p), q in zip(policy.named_parameters(), ref.parameters()):
        assert p.grad is not None and q.grad is not None, name
        assert torch.allclose(p.grad, q.grad, rtol=1e-5, atol=1e-5), (name, float((p.grad - q.grad).abs().max()))
        assert float((q.grad - 0.5).abs().max()) > 0, name  # every parameter took part


def test_value_term_none_leaves_the_critic_gradient_alone() -> None:
    torch.manual_seed(8)
    policy = ActorCritic(4, SPECS["discrete"])
    opt = adam(policy.stacked_parameters(), lr=1e-3)
    assert policy._stacked_networks() is not None
    opt.zero_grad()
    _, _, _, backward = policy.evaluate_actions_vjp(torch.randn(16, 4), torch.randint(0, 3, (16,)))
    backward(torch.ones(16), None, None)
    assert all(float(p.grad.abs().max()) == 0 for p in policy.critic_parameters())  # type: ignore[union-attr]
    assert all(float(p.grad.abs().max()) > 0 for p in policy.actor_parameters())  # type: ignore[union-attr]


def test_layer_order_puts_each_hidden_layer_side_by_side() -> None:
    policy = ActorCritic(4, SPECS["box"], hidden=(32, 16))
    order = policy.stacked_parameters()
    assert sorted(map(id, order)) == sorted(map(id, policy.parameters()))  # a permutation of them all
    FlatAdam(order)
    for a, c in zip(list(policy.actor)[:-1:2], list(policy.critic)[:-1:2]):
        stacked = stacked_view(a.weight.detach(), c.weight.detach())
        assert stacked is not None and torch.equal(stacked[0], a.weight) and torch.equal(stacked[1], c.weight)
        assert stacked_view(a.bias.detach(), c.bias.detach()) is not None


def test_networks_that_cannot_be_stacked_take_the_autograd_path() -> None:
    spec = SPECS["discrete"]
    assert stacked_layer_order(ActorCritic(4, spec, activation="elu").actor,
                               ActorCritic(4, spec, activation="elu").critic) is None
    assert ActorCritic(4, spec, critic=False)._stacked_networks() is None
    image = ActorCritic(36 * 36, spec, image={"shape": [36, 36], "layout": "HWC"})
    assert image.stacked_parameters() == list(image.parameters())
    assert image._stacked_networks() is None
    # parameters in the module's own order: actor and critic layers are not adjacent
    policy = ActorCritic(4, spec)
    FlatAdam(policy.parameters())
    assert policy._stacked_networks() is None


def test_moved_parameters_fall_back_then_return_to_the_stacked_path() -> None:
    torch.manual_seed(9)
    policy = ActorCritic(4, SPECS["discrete"])
    opt = adam(policy.stacked_parameters(), lr=1e-3)
    assert policy._stacked_networks() is not None
    new = torch.nn.utils.parameters_to_vector(policy.parameters()) + 0.01
    vector_to_parameters(new, policy.parameters())  # rebinds every parameter outside the buffer
    assert policy._stacked_networks() is None  # the old views would read stale values
    ref = copy.deepcopy(policy)
    obs, actions = torch.randn(8, 4), torch.randint(0, 3, (8,))
    lp, _, _, _ = policy.evaluate_actions_vjp(obs, actions)
    assert torch.allclose(lp, ref.evaluate_actions(obs, actions)[0].detach())
    opt.zero_grad()  # the optimiser moves them back into its buffer, keeping the new values
    assert policy._stacked_networks() is not None
    lp, _, _, _ = policy.evaluate_actions_vjp(obs, actions)
    assert torch.allclose(lp, ref.evaluate_actions(obs, actions)[0].detach())


def test_ppo_update_runs_the_stacked_path_and_copies_drop_its_views() -> None:
    policy = ActorCritic(4, SPECS["discrete"])
    opts = ppo.make_optimizers(policy, PPOConfig(env_id="CartPole-v1"))
    assert policy._stacked_networks() is not None
    for twin in (copy.deepcopy(policy), pickle.loads(pickle.dumps(policy))):
        assert twin._stacked is None
        assert twin._stacked_networks() is None  # its own parameters are in no flat buffer
    assert opts["all"].param_groups[0]["layout"][:2] == [[64, 4], [64, 4]]


def test_optimiser_state_in_another_parameter_order_is_refused() -> None:
    policy = ActorCritic(4, SPECS["box"])
    saved = FlatAdam(copy.deepcopy(policy).parameters()).state_dict()
    with pytest.raises(ValueError, match="orders the parameters differently"):
        FlatAdam(policy.stacked_parameters()).load_state_dict(saved)

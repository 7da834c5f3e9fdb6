"""The actor and critic MLPs run as one stacked network, forward and backward written out.

On a CPU, one PPO or A2C minibatch step of a 2x64 actor-critic costs more in per-op dispatch
than in arithmetic, and autograd adds a graph node (and its bookkeeping) per op. The actor and
the critic have the same hidden layers, so each hidden layer of both is one batched matmul over a
``[2, out, in]`` weight, when the two networks' tensors of a layer sit side by side in memory (the
flat optimiser lays them out so, given ``ActorCritic.stacked_parameters()``'s order). The backward
pass is the chain rule by hand: per hidden layer one activation derivative, one batched matmul for
the weight gradients, one sum for the biases and one batched matmul back to the layer's input. No
autograd graph is built; gradients accumulate into the parameters' ``.grad`` views in place, as
``backward()`` would.

Row l of a stacked tensor is the actor's (0) or the critic's (1). With h_0 = x and for each
hidden layer l: z_l = h_{l-1} W_l^T + b_l, h_l = act(z_l); the actor's output is
h_L[0] W_a^T + b_a and the value h_L[1] W_c^T + b_c. Going back, with g_h the loss gradient at
h_l: g_z = g_h * act'(z_l), dW_l = g_z^T h_{l-1}, db_l = sum_batch g_z, g_h(l-1) = g_z W_l.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import cast

import torch
from torch import nn

__all__ = ["StackedActorCritic", "stacked_view", "stacked_layer_order", "mlp_layers"]

# The activation's derivative from its *output*: tanh' = 1 - tanh^2; relu' = [relu > 0].
_ACTIVATIONS: dict[type[nn.Module], tuple[Callable[[torch.Tensor], torch.Tensor],
                                          Callable[[torch.Tensor, torch.Tensor], torch.Tensor]]] = {
    nn.Tanh: (torch.tanh_, lambda g, y: torch.ops.aten.tanh_backward(g, y)),
    nn.ReLU: (torch.relu_, lambda g, y: torch.ops.aten.threshold_backward(g, y, 0.0)),
}


def mlp_layers(net: nn.Sequential) -> tuple[list[nn.Linear], type[nn.Module]] | None:
    """(linear layers, activation type) of an ``mlp()``: Linear, act, ..., Linear; else None."""
    layers = list(net)
    if len(layers) < 3 or len(layers) % 2 == 0:
        return None
    linears = layers[0::2]
    acts = layers[1::2]
    kind = type(acts[0])
    if kind not in _ACTIVATIONS or any(type(a) is not kind for a in acts):
        return None
    if any(type(lin) is not nn.Linear or lin.bias is None for lin in linears):
        return None
    return linears, kind  # type: ignore[return-value]


def stacked_layer_order(actor: nn.Sequential, critic: nn.Sequential | None) -> list[nn.Parameter] | None:
    """The two networks' parameters with each hidden layer's actor and critic weight (and bias)
    adjacent, then the output layers: the order in which a flat buffer stacks them. None when the
    networks are not two ``mlp()``s with the same hidden layers and activation."""
    if critic is None:
        return None
    a, c = mlp_layers(actor), mlp_layers(critic)
    if a is None or c is None or a[1] is not c[1] or len(a[0]) != len(c[0]):
        return None
    hidden_a, hidden_c = a[0][:-1], c[0][:-1]
    if any(x.weight.shape != y.weight.shape for x, y in zip(hidden_a, hidden_c)):
        return None
    order: list[torch.Tensor] = []
    for x, y in zip(hidden_a, hidden_c):
        order += [x.weight, y.weight, x.bias, y.bias]
    for out in (a[0][-1], c[0][-1]):
        order += [out.weight, out.bias]
    return cast("list[nn.Parameter]", order)


def stacked_view(first: torch.Tensor, second: torch.Tensor) -> torch.Tensor | None:
    """A ``[2, *first.shape]`` view over ``first`` and ``second`` when ``second`` directly follows
    ``first`` in one storage (both contiguous, same shape and dtype); else None."""
    if (first.shape != second.shape or first.dtype != second.dtype or first.device != second.device
            or not first.is_contiguous() or not second.is_contiguous()):
        return None
    if first.untyped_storage().data_ptr() != second.untyped_storage().data_ptr():
        return None
    if second.storage_offset() != first.storage_offset() + first.numel():
        return None
    return first.as_strided((2, *first.shape), (first.numel(), *first.stride()))


def _grad(p: torch.Tensor) -> torch.Tensor:
    if p.grad is None:
        raise ValueError("a stacked parameter needs a gradient buffer")
    return p.grad


class StackedActorCritic:
    """Stacked views of an actor-critic's parameters and gradients, with the hand-written passes.

    ``build`` returns None unless every hidden layer's actor and critic tensors are adjacent and
    every parameter has a gradient buffer (a flat optimiser over ``stacked_layer_order``); the
    views stay valid as long as those storages do (``key`` tells when to rebuild).
    """

    def __init__(self, weights: list[torch.Tensor], biases: list[torch.Tensor], grad_weights: list[torch.Tensor],
                 grad_biases: list[torch.Tensor], actor_out: nn.Linear, critic_out: nn.Linear,
                 activation: type[nn.Module]) -> None:
        self.weights, self.biases = weights, biases  # [2, out, in], [2, 1, out]
        self.grad_weights, self.grad_biases = grad_weights, grad_biases
        # the output layers' weights, biases and gradients, detached once (views of the same storage)
        self.actor_w, self.actor_b = actor_out.weight.detach(), actor_out.bias.detach()
        self.critic_w, self.critic_b = critic_out.weight.detach(), critic_out.bias.detach()
        self.g_actor_w, self.g_actor_b = _grad(actor_out.weight), _grad(actor_out.bias)
        self.g_critic_w, self.g_critic_b = _grad(critic_out.weight), _grad(critic_out.bias)
        self.activation = activation
        self.act, self.act_backward = _ACTIVATIONS[activation]

    @staticmethod
    def key(params: list[nn.Parameter]) -> tuple[int, ...]:
        """Where each parameter and gradient lives: the views are valid while this is unchanged."""
        return tuple([p.data_ptr() for p in params] + [0 if p.grad is None else p.grad.data_ptr() for p in params])

    @classmethod
    def build(cls, actor: nn.Sequential, critic: nn.Sequential | None) -> StackedActorCritic | None:
        order = stacked_layer_order(actor, critic)
        if order is None or any(p.grad is None for p in order):
            return None
        weights, biases, grad_weights, grad_biases = [], [], [], []
        hidden = order[:-4]
        for i in range(0, len(hidden), 4):
            wa, wc, ba, bc = hidden[i:i + 4]
            views = (stacked_view(wa.detach(), wc.detach()), stacked_view(ba.detach(), bc.detach()),
                     stacked_view(wa.grad, wc.grad), stacked_view(ba.grad, bc.grad))  # type: ignore[arg-type]
            if any(v is None for v in views):
                return None
            w, b, gw, gb = views
            assert w is not None and b is not None and gw is not None and gb is not None
            weights.append(w)
            biases.append(b.unsqueeze(1))
            grad_weights.append(gw)
            grad_biases.append(gb.unsqueeze(1))
        assert critic is not None
        actor_out, critic_out = actor[-1], critic[-1]
        assert isinstance(actor_out, nn.Linear) and isinstance(critic_out, nn.Linear)
        return cls(weights, biases, grad_weights, grad_biases, actor_out, critic_out, type(actor[1]))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        """(actor output ``[B, out]``, V(s) ``[B]``, the stacked hidden activations), no graph."""
        h = obs.unsqueeze(0).expand(2, *obs.shape)
        hidden = [h]
        for w, b in zip(self.weights, self.biases):
            h = self.act(torch.baddbmm(b, h, w.transpose(1, 2)))
            hidden.append(h)
        out = torch.addmm(self.actor_b, h[0], self.actor_w.t())
        value = torch.addmm(self.critic_b, h[1], self.critic_w.t()).squeeze(-1)
        return out, value, hidden

    def backward(self, hidden: list[torch.Tensor], g_out: torch.Tensor, g_value: torch.Tensor | None) -> None:
        """Accumulate into the parameters' gradients the loss gradient whose derivatives at the
        actor's output and at V(s) are ``g_out`` and ``g_value`` (``None``: no value term)."""
        top = hidden[-1]
        self.g_actor_w.addmm_(g_out.t(), top[0])
        self.g_actor_b.add_(g_out.sum(0))
        g_h = torch.empty_like(top)
        torch.mm(g_out, self.actor_w, out=g_h[0])
        if g_value is None:
            g_h[1].zero_()
        else:
            g_col = g_value.unsqueeze(-1)
            self.g_critic_w.addmm_(g_col.t(), top[1])
            self.g_critic_b.add_(g_value.sum())
            torch.mul(g_col, self.critic_w, out=g_h[1])
        for layer in range(len(self.weights) - 1, -1, -1):
            g_z = self.act_backward(g_h, hidden[layer + 1])
            self.grad_weights[layer].baddbmm_(g_z.transpose(1, 2), hidden[layer])
            self.grad_biases[layer].add_(g_z.sum(1, keepdim=True))
            if layer > 0:
                g_h = torch.bmm(g_z, self.weights[layer])

"""Where an accelerator finds an actor-critic's tensors: the memory layout it reads, no math.

The compiled step kernel runs each hidden layer of the actor and the critic as one batched
matmul over a ``[2, out, in]`` weight, which needs the two networks' tensors of a layer side by
side in one storage. ``parameter_order`` is the order that puts them so in a flat optimiser's
buffer; ``stacked_views`` finds the views over that buffer (None where the layout is not there).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import torch
from torch import nn

from ascent.optim import storage_key

__all__ = ["mlp_layers", "parameter_order", "stacked_view", "StackedViews", "stacked_views"]

ACTIVATIONS = (nn.Tanh, nn.ReLU)


def mlp_layers(net: nn.Sequential) -> tuple[list[nn.Linear], type[nn.Module]] | None:
    """(linear layers, activation type) of an ``mlp()``: Linear, act, ..., Linear; else None."""
    layers = list(net)
    if len(layers) < 3 or len(layers) % 2 == 0:
        return None
    linears, acts = layers[0::2], layers[1::2]
    kind = type(acts[0])
    if kind not in ACTIVATIONS or any(type(a) is not kind for a in acts):
        return None
    if any(type(lin) is not nn.Linear or lin.bias is None for lin in linears):
        return None
    return linears, kind  # type: ignore[return-value]


def _hidden_pairs(actor: nn.Sequential, critic: nn.Sequential | None) -> list[tuple[nn.Linear, nn.Linear]] | None:
    if critic is None:
        return None
    a, c = mlp_layers(actor), mlp_layers(critic)
    if a is None or c is None or a[1] is not c[1] or len(a[0]) != len(c[0]):
        return None
    pairs = list(zip(a[0][:-1], c[0][:-1]))
    if any(x.weight.shape != y.weight.shape for x, y in pairs):
        return None
    return pairs


def parameter_order(policy: Any) -> list[nn.Parameter]:
    """Every parameter of ``policy``, with each hidden layer's actor and critic weight (and bias)
    adjacent where the two MLPs have the same hidden layers, then the output layers, then the
    rest. Any order gives the same training; this one lets the step kernel read the flat buffer."""
    actor, critic = policy.actor, policy.critic  # type: ignore[union-attr]
    pairs = _hidden_pairs(actor, critic)
    if pairs is None:
        return list(policy.parameters())
    order: list[torch.Tensor] = []
    for x, y in pairs:
        order += [x.weight, y.weight, x.bias, y.bias]
    for out in (actor[-1], critic[-1]):
        order += [out.weight, out.bias]
    seen = {id(p) for p in order}
    return cast("list[nn.Parameter]", order) + [p for p in policy.parameters() if id(p) not in seen]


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


@dataclass
class StackedViews:
    """Views of an actor-critic's parameters and gradients as the step kernel reads them."""

    weights: list[torch.Tensor]  # per hidden layer [2, out, in]: actor's, critic's
    biases: list[torch.Tensor]  # [2, 1, out]
    grad_weights: list[torch.Tensor]
    grad_biases: list[torch.Tensor]
    actor_out: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]  # weight, bias, their grads
    critic_out: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]
    activation: type[nn.Module]
    key: tuple[int, ...]  # where every tensor lived when the views were made


def stacked_views(actor: nn.Sequential, critic: nn.Sequential | None) -> StackedViews | None:
    """The views, or None unless every hidden layer's actor and critic tensors are adjacent and
    every parameter has a gradient buffer (a flat optimiser over ``parameter_order``)."""
    pairs = _hidden_pairs(actor, critic)
    if pairs is None or critic is None:
        return None
    actor_out, critic_out = actor[-1], critic[-1]
    params = [*actor.parameters(), *critic.parameters()]
    if any(p.grad is None for p in params):
        return None
    weights, biases, grad_weights, grad_biases = [], [], [], []
    for x, y in pairs:
        views = (stacked_view(x.weight.detach(), y.weight.detach()), stacked_view(x.bias.detach(), y.bias.detach()),
                 stacked_view(x.weight.grad, y.weight.grad), stacked_view(x.bias.grad, y.bias.grad))  # type: ignore[arg-type]
        if any(v is None for v in views):
            return None
        w, b, gw, gb = cast("tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]", views)
        weights.append(w)
        biases.append(b.unsqueeze(1))
        grad_weights.append(gw)
        grad_biases.append(gb.unsqueeze(1))
    assert isinstance(actor_out, nn.Linear) and isinstance(critic_out, nn.Linear)
    ends = tuple((lin.weight.detach(), lin.bias.detach(), lin.weight.grad, lin.bias.grad)
                 for lin in (actor_out, critic_out))
    return StackedViews(weights, biases, grad_weights, grad_biases, ends[0], ends[1],  # type: ignore[arg-type]
                        type(actor[1]), storage_key(params))

"""The compiled value step (``ascent.kernels.ValueStepKernel``) as the accelerator of TRPO's
``critic_loss``: its critic is fitted apart from the policy, on minibatches, by
mean((V(s) - return)^2), which autograd runs as a dozen small ops per minibatch (~0.3 ms for
128 rows of a 64-64 MLP here) and the kernel as one call (~0.05 ms).

It covers a critic that is an ``mlp()`` (tanh or ReLU) of float32 CPU tensors with no shared
encoder, whose gradients exist as tensors (a flat optimiser keeps them as views of its buffer).
"""

from __future__ import annotations

import weakref
from dataclasses import fields
from typing import Any

from ascent.accel import Metrics, register
from ascent.accel.layout import mlp_layers
from ascent.config import TRPOConfig
from ascent.kernels import ValueStepKernel, load

# No TRPO config field enters the critic's regression gradient: every one is how data is
# collected and estimated, the actor's step, or how the minibatches are split and stepped. A
# field added to TRPOConfig later is not in this set, and its runs take autograd until it is.
_TRPO_FIELDS = frozenset(f.name for f in fields(TRPOConfig))


class CompiledValueStep:
    """``ValueStepKernel`` behind the accelerator interface, for TRPO's ``critic_loss``."""

    algo = "trpo"
    name = "compiled value step (ascent.kernels)"
    fields = _TRPO_FIELDS

    def __init__(self) -> None:
        self._kernels: weakref.WeakKeyDictionary[Any, ValueStepKernel] = weakref.WeakKeyDictionary()

    def supports(self, policy: Any, cfg: Any) -> str | None:
        if load() is None:
            return "no compiled library (no C compiler, or ASCENT_KERNELS=0)"
        if self._kernel(policy) is None:
            return "covers a tanh/ReLU MLP critic, float32 on the CPU, without a shared encoder"
        return None

    def _kernel(self, policy: Any) -> ValueStepKernel | None:
        if policy.critic is None or getattr(policy, "encoder", None) is not None:
            return None
        kernel = self._kernels.get(policy)
        if kernel is None:
            layers = mlp_layers(policy.critic)
            if layers is None:
                return None
            try:
                kernel = ValueStepKernel(*layers)
            except ValueError:  # not float32 CPU, or not one output
                return None
            self._kernels[policy] = kernel
        return kernel

    def gradient(self, policy: Any, batch: Any, cfg: Any, progress: float) -> Metrics | None:
        kernel = self._kernel(policy)
        loss = None if kernel is None else kernel(batch.obs, batch.returns)
        return None if loss is None else {"loss/value": loss}


VALUE_STEP = register(CompiledValueStep())

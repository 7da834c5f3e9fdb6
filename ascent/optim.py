"""Adam and RMSprop over one flat buffer: the optimisers for small networks.

A 2x64 actor-critic has a dozen parameter tensors, and on a CPU each tensor op costs a few
microseconds of dispatch whatever its size. ``torch.optim``'s step, ``zero_grad`` and
``clip_grad_norm_`` walk those tensors in Python (grouping, state lookups, per-tensor norms), which
measured ~300 µs per minibatch step here, more than the arithmetic of the network's backward pass.
These optimisers move every parameter into one contiguous buffer (each ``nn.Parameter`` becomes a
view of it, so modules, ``state_dict`` and autograd see no difference) and keep every ``.grad`` a
view of one gradient buffer, which autograd accumulates into in place. Then zeroing, clipping and
the update are each one or two ops on one tensor, whatever the number of layers.

The arithmetic is torch's own: Adam is ``torch._fused_adam_`` (the kernel behind
``Adam(fused=True)``) on the flat tensors; RMSprop is the same three in-place ops as
``torch.optim.RMSprop``'s. One difference from ``torch.optim``: a parameter that got no gradient in
a backward pass has a zero gradient here, not ``None``, so it is stepped with zero (its moments
decay). Every algorithm in ascent gives every parameter of its optimiser a gradient each step.

If something outside the optimiser rebinds a parameter's storage or gradient (``module.to()``,
``vector_to_parameters``, ``module.zero_grad()`` setting grads to ``None``), the next ``step`` or
``zero_grad`` notices and moves the parameters back into the buffers, keeping their current values.
"""

from __future__ import annotations

import operator
from collections.abc import Iterable

import torch
from torch import nn
from torch.optim.optimizer import _global_optimizer_post_hooks, _global_optimizer_pre_hooks

from ascent.kernels import library

__all__ = ["FlatAdam", "FlatRMSprop", "adam", "rmsprop", "clip_and_step", "clip_grads", "flat_optimizer_supported",
           "storage_key"]

_data_ptr = torch.Tensor.data_ptr
_grad_of = operator.attrgetter("grad")


def storage_key(params: list[nn.Parameter]) -> tuple[int, ...]:
    """Where each parameter and gradient lives (0 for a missing gradient): buffers and views bound
    to them stay valid while this is unchanged."""
    try:  # map: C loops, as this is checked at every minibatch step
        return (*map(_data_ptr, params), *map(_data_ptr, map(_grad_of, params)))
    except TypeError:  # some gradient is None
        return (*map(_data_ptr, params), *(0 if p.grad is None else p.grad.data_ptr() for p in params))


def flat_optimizer_supported(params: Iterable[nn.Parameter]) -> bool:
    """One buffer needs one device and one floating dtype, and the fused kernel CPU or CUDA."""
    params = list(params)
    if not params:
        return False
    dev, dtype = params[0].device, params[0].dtype
    return dev.type in ("cpu", "cuda") and dtype.is_floating_point and all(
        p.device == dev and p.dtype == dtype and not p.is_sparse for p in params
    )


class _FlatOptimizer(torch.optim.Optimizer):
    """The flat buffers and their upkeep; subclasses define ``_update``.

    Optimiser state (moments) lives under the first parameter as flat tensors, so the base class's
    ``state_dict`` and ``load_state_dict`` (and with them checkpoints and exact resume) work as is.
    """

    def __init__(self, params: Iterable[nn.Parameter], defaults: dict) -> None:
        params = list(params)
        if not flat_optimizer_supported(params):
            raise ValueError("a flat optimiser needs parameters of one floating dtype on one CPU or CUDA device")
        # the order of the parameters in the buffer, which a saved state must share
        defaults = {**defaults, "layout": [list(p.shape) for p in params]}
        super().__init__(params, defaults)
        if len(self.param_groups) != 1:
            raise ValueError("a flat optimiser takes one parameter group")
        self._params: list[nn.Parameter] = list(self.param_groups[0]["params"])
        numel = sum(p.numel() for p in self._params)
        self.flat = torch.empty(numel, device=self._params[0].device, dtype=self._params[0].dtype)
        self.flat_grad = torch.zeros_like(self.flat)
        self._bound_since_step = False  # whether zero_grad has checked the bindings since the last step
        self._bind()
        # the compiled update (ascent.kernels) for a float32 CPU buffer: each step one pass over
        # the buffer instead of a few torch ops (and their dispatch); None: torch's ops
        self._kernels = library() if self.flat.dtype == torch.float32 and self.flat.device.type == "cpu" else None

    def _bind(self) -> None:
        """Copy each parameter's current value (and gradient) into the buffers and make it a view."""
        offset = 0
        with torch.no_grad():
            for p in self._params:
                n = p.numel()
                self.flat[offset:offset + n].copy_(p.detach().reshape(-1))
                grad = self.flat_grad[offset:offset + n]
                if p.grad is not None:
                    grad.copy_(p.grad.reshape(-1))
                else:
                    grad.zero_()
                p.data = self.flat[offset:offset + n].view_as(p)
                p.grad = grad.view_as(p)
                offset += n
        self._key = storage_key(self._params)

    def _ensure_bound(self) -> None:
        if storage_key(self._params) != self._key:  # (a gradient set to None reads as 0: rebound too)
            self._bind()
        self._bound_since_step = True

    def _ensure_bound_once(self) -> None:
        # clipping sits between zero_grad and step, which both check: once a step is enough there
        if not self._bound_since_step:
            self._ensure_bound()

    def load_state_dict(self, state_dict: dict) -> None:
        saved = state_dict.get("state", {})
        flat_sized = all(t.numel() == self.flat.numel() for k, t in saved.get(0, {}).items() if k != "step")
        if set(saved) - {0} or not flat_sized:
            raise ValueError("the saved optimiser state is per parameter, not one flat buffer (a checkpoint "
                             "written before ascent's flat optimisers); start the run afresh")
        groups = state_dict.get("param_groups", [{}])
        if not groups or groups[0].get("layout") != self.param_groups[0]["layout"]:
            raise ValueError("the saved optimiser state orders the parameters differently from this policy's "
                             "(a checkpoint from another ascent version or network); start the run afresh")
        group = self.param_groups[0]
        group.update({k: v for k, v in groups[0].items() if k != "params"})
        # as torch.optim does: moments on the parameters' device and dtype, the step count as saved
        self.state[self._params[0]] = {
            k: t.to(self.flat.device).clone() if k == "step" else t.to(self.flat.device, self.flat.dtype).clone()
            for k, t in saved.get(0, {}).items()}

    # torch.optim.Optimizer's add_param_group, state_dict and load_state_dict are wrapped so that
    # their first call imports torch._dynamo (~1.4 s here, longer than a CartPole run); one flat
    # group and one state entry need none of their generality, so these write the same format.
    def add_param_group(self, param_group: dict) -> None:
        if self.param_groups:
            raise ValueError("a flat optimiser takes one parameter group")
        params = list(param_group["params"])
        if any(not isinstance(p, torch.Tensor) or not p.is_leaf for p in params):
            raise ValueError("a flat optimiser optimises leaf tensors only")
        if len({id(p) for p in params}) != len(params):
            raise ValueError("a parameter appears twice in the optimiser's list")
        self.param_groups.append({**self.defaults, **param_group, "params": params})

    def state_dict(self) -> dict:
        """``torch.optim.Optimizer.state_dict``'s format: parameters by index, the state under 0."""
        group = {k: v for k, v in self.param_groups[0].items() if k != "params"}
        group["params"] = list(range(len(self._params)))
        state = self.state.get(self._params[0])
        return {"state": {0: dict(state)} if state else {}, "param_groups": [group]}

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Zero the gradient buffer (``set_to_none`` is ignored: the gradients stay views of it)."""
        self._ensure_bound()
        self.flat_grad.zero_()

    def clip_grad_norm(self, max_norm: float) -> torch.Tensor:
        """``nn.utils.clip_grad_norm_`` on the gradient buffer: scale the gradients to a total L2 norm
        of at most ``max_norm`` (``max_norm <= 0``: no clipping); return the norm before."""
        self._ensure_bound()
        norm = self._clip(max_norm)
        return torch.tensor(norm) if isinstance(norm, float) else norm

    def clip_and_step(self, max_norm: float) -> float | torch.Tensor:
        """``clip_grad_norm`` then ``step``, checking the buffers' bindings once: the norm before
        clipping, a float from the compiled pass (a tensor on the device otherwise, unread)."""
        self._ensure_bound()  # something may have rebound a parameter since zero_grad
        norm = self._clip(max_norm)
        self._step(check=False)
        return norm

    def _clip(self, max_norm: float) -> float | torch.Tensor:
        """The clipping on bound buffers: a float from the compiled pass, else a tensor."""
        if self._kernels is not None:
            return self._kernels.ascent_clip_grad_norm(self.flat_grad.numel(), self.flat_grad.data_ptr(), max_norm)
        norm = torch.linalg.vector_norm(self.flat_grad)
        if max_norm > 0:
            # The same coefficient as torch's: max_norm / (norm + 1e-6), capped at 1.
            self.flat_grad.mul_(torch.clamp(max_norm / (norm + 1e-6), max=1.0))
        return norm

    def step(self, closure: None = None) -> None:  # type: ignore[override]
        if closure is not None:
            raise ValueError("flat optimisers take no closure")
        self._step(check=True)

    def _step(self, check: bool) -> None:
        pre_hooks = (*_global_optimizer_pre_hooks.values(), *self._optimizer_step_pre_hooks.values())
        for pre_hook in pre_hooks:
            pre_hook(self, (), {})
        if check or pre_hooks:  # a hook may have rebound a parameter
            self._ensure_bound()
        state = self.state[self._params[0]]
        if not state:
            state.update(self._init_state())
        # flat and flat_grad are plain tensors outside autograd: the update needs no no_grad()
        self._update(self.param_groups[0], state)
        self._bound_since_step = False
        for post_hook in (*self._optimizer_step_post_hooks.values(), *_global_optimizer_post_hooks.values()):
            post_hook(self, (), {})

    # torch.optim wraps an optimiser's step in a profiler range (record_function), which measured
    # ~70 µs per call here, longer than the update itself; marked as already wrapped, this step
    # runs the step hooks itself.
    step.hooked = True  # type: ignore[attr-defined]

    def _init_state(self) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def _update(self, group: dict, state: dict) -> None:
        raise NotImplementedError


class FlatAdam(_FlatOptimizer):
    """Adam (Kingma & Ba, 2015) with torch's bias correction, fused into one kernel on one buffer."""

    def __init__(self, params: Iterable[nn.Parameter], lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        super().__init__(params, {"lr": lr, "betas": betas, "eps": eps})

    def _init_state(self) -> dict[str, torch.Tensor]:
        # The step count is a float32 tensor on the parameters' device, as fused Adam keeps it.
        return {"step": torch.zeros((), dtype=torch.float32, device=self.flat.device),
                "exp_avg": torch.zeros_like(self.flat), "exp_avg_sq": torch.zeros_like(self.flat)}

    def _update(self, group: dict, state: dict) -> None:
        beta1, beta2 = group["betas"]
        state["step"] += 1  # the kernel reads the count already advanced, as torch.optim.Adam leaves it
        if self._kernels is not None:
            self._kernels.ascent_adam(self.flat.numel(), self.flat.data_ptr(), self.flat_grad.data_ptr(),
                                      state["exp_avg"].data_ptr(), state["exp_avg_sq"].data_ptr(),
                                      float(state["step"]), float(group["lr"]), beta1, beta2, group["eps"])
            return
        torch._fused_adam_(  # type: ignore[attr-defined]
            [self.flat], [self.flat_grad], [state["exp_avg"]], [state["exp_avg_sq"]], [], [state["step"]],
            lr=float(group["lr"]), beta1=beta1, beta2=beta2, weight_decay=0.0, eps=group["eps"],
            amsgrad=False, maximize=False,
        )


class FlatRMSprop(_FlatOptimizer):
    """RMSprop without momentum or centring (``torch.optim.RMSprop``'s defaults), on one buffer."""

    def __init__(self, params: Iterable[nn.Parameter], lr: float = 1e-2, alpha: float = 0.99,
                 eps: float = 1e-8) -> None:
        super().__init__(params, {"lr": lr, "alpha": alpha, "eps": eps})

    def _init_state(self) -> dict[str, torch.Tensor]:
        return {"step": torch.zeros((), dtype=torch.float32), "square_avg": torch.zeros_like(self.flat)}

    def _update(self, group: dict, state: dict) -> None:
        # The ops of torch.optim.RMSprop, in its order, so the two agree to the last bit.
        state["step"] += 1
        square_avg = state["square_avg"]
        if self._kernels is not None:
            alpha = group["alpha"]
            self._kernels.ascent_rmsprop(self.flat.numel(), self.flat.data_ptr(), self.flat_grad.data_ptr(),
                                         square_avg.data_ptr(), group["lr"], alpha, 1 - alpha, group["eps"])
            return
        square_avg.mul_(group["alpha"]).addcmul_(self.flat_grad, self.flat_grad, value=1 - group["alpha"])
        self.flat.addcdiv_(self.flat_grad, square_avg.sqrt().add_(group["eps"]), value=-group["lr"])


def clip_and_step(opt: torch.optim.Optimizer, max_norm: float) -> float | torch.Tensor:
    """``clip_grads(opt, max_norm)`` then ``opt.step()``; returns the norm before clipping (a float
    where the flat optimiser's compiled pass computed it, else a tensor, not read, so no sync)."""
    if isinstance(opt, _FlatOptimizer):
        return opt.clip_and_step(max_norm)
    norm = clip_grads(opt, max_norm)
    opt.step()
    return norm


def clip_grads(opt: torch.optim.Optimizer, max_norm: float) -> torch.Tensor:
    """Clip the gradients of everything ``opt`` steps to a total L2 norm of ``max_norm`` (no clipping
    when ``max_norm <= 0``); return the norm before clipping, as a tensor."""
    if isinstance(opt, _FlatOptimizer):
        return opt.clip_grad_norm(max_norm)
    params = [p for group in opt.param_groups for p in group["params"]]
    if max_norm > 0:
        return nn.utils.clip_grad_norm_(params, max_norm, foreach=True)
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(())
    return torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))


def adam(params: Iterable[nn.Parameter], lr: float, eps: float = 1e-8) -> torch.optim.Optimizer:
    """Adam over one flat buffer (``ascent.optim``: one fused kernel for every parameter, and no
    import of torch._dynamo, which torch.optim.Adam's first call pays) where the parameters allow
    it, else torch's Adam."""
    params = list(params)
    if flat_optimizer_supported(params):
        return FlatAdam(params, lr=lr, eps=eps)
    return torch.optim.Adam(params, lr=lr, eps=eps)


def rmsprop(params: Iterable[nn.Parameter], lr: float, alpha: float = 0.99, eps: float = 1e-8) -> torch.optim.Optimizer:
    """RMSprop (no momentum, not centred) over one flat buffer where the parameters allow it."""
    params = list(params)
    if flat_optimizer_supported(params):
        return FlatRMSprop(params, lr=lr, alpha=alpha, eps=eps)
    return torch.optim.RMSprop(params, lr=lr, alpha=alpha, eps=eps, foreach=True)

"""Accelerators: faster ways to compute a gradient that an algorithm's ``loss()`` already defines.

An algorithm's objective is written once, in autograd, in ``ascent.algos.<name>.loss``. An
accelerator is a cache of that computation (today: the compiled actor-critic step and value step in
``ascent.kernels``). Each registers for one algorithm and declares, through ``supports``, the
policies it covers and an explicit allow-list of the config fields it knows: a field it does not
know, a head or a network it does not cover, and the run takes autograd of ``loss()`` by itself.

``Gradient`` is what the algorithms call for a minibatch's gradient. At its first call in a run it
computes both the accelerator's gradient and autograd's on the same minibatch and compares them,
there and at a perturbed copy of that point (parameters moved, old log-probabilities shifted),
where no term's gradient vanishes as some do at a fresh policy; on a mismatch the run goes on
with autograd and says so in one line. An edited ``loss()`` can
therefore never be ignored silently, even where no config field changed.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import fields, is_dataclass, replace
from typing import Any, Protocol

import torch

from ascent.accel.layout import parameter_order
from ascent.returns import gae as reference_gae

__all__ = ["Accelerator", "Gradient", "gae", "read_metrics", "LossFn", "register", "registered", "select", "parameter_order",
           "unknown_fields", "SELF_CHECK_RTOL"]

Metrics = dict[str, Any]  # detached tensors (autograd) or floats (a kernel), by name
LossFn = Callable[..., "tuple[torch.Tensor, Metrics]"]
"""``loss(policy, batch, cfg, progress) -> (loss to minimise, detached metrics)``."""

SELF_CHECK_RTOL = 1e-4
"""How far an accelerator's gradient may stray from autograd's at the self-check, in each tensor
relative to that tensor's largest entry: float32 reassociation gives ~1e-6; a missing or changed
loss term gives far more."""


def gae(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor, terminated: torch.Tensor,
        dones: torch.Tensor, gamma: float, lam: float) -> torch.Tensor:
    """``ascent.returns.gae``, by its compiled pass (equal to the bit; tested) where that applies:
    the tensor loop costs ~T ops of dispatch."""
    from ascent.kernels import gae as compiled_gae

    args = (rewards, values, next_values, terminated, dones, gamma, lam)
    out = compiled_gae(*args)
    return reference_gae(*args) if out is None else out


def read_metrics(metrics: Metrics) -> dict[str, float]:
    """Metrics as floats, with one read for all the tensors among them (a sync on CUDA)."""
    tensors = [k for k, v in metrics.items() if isinstance(v, torch.Tensor)]
    out = {k: float(v) for k, v in metrics.items() if not isinstance(v, torch.Tensor)}
    if tensors:
        out.update(zip(tensors, torch.stack([metrics[k].detach().float() for k in tensors]).tolist()))  # type: ignore[union-attr]
    return {k: out[k] for k in metrics}


class Accelerator(Protocol):
    """A faster gradient of one algorithm's ``loss()`` for the cases it declares."""

    name: str
    algo: str
    fields: frozenset[str]
    """Every config field it knows: the ones it implements and the ones that do not enter the
    minibatch gradient. A config with any other field is not its case."""

    def supports(self, policy: Any, cfg: Any) -> str | None:
        """None where it covers this policy and config; else why not, in a few words."""

    def gradient(self, policy: Any, batch: Any, cfg: Any, progress: float) -> Metrics | None:
        """Accumulate the gradient of ``loss(policy, batch, cfg, progress)`` into the parameters'
        ``.grad`` and return loss()'s metrics; None where it cannot run now (the parameters moved)."""


_REGISTRY: list[Accelerator] = []


def register(accelerator: Accelerator) -> Accelerator:
    _REGISTRY.append(accelerator)
    return accelerator


def registered() -> list[Accelerator]:
    _load_builtin()
    return list(_REGISTRY)


def _load_builtin() -> None:
    from ascent.accel import actor_critic, critic  # noqa: F401 - registers the compiled steps


def unknown_fields(cfg: Any, known: frozenset[str]) -> list[str]:
    """The config's fields outside ``known``, sorted."""
    return sorted(f.name for f in fields(cfg) if f.name not in known)


def select(algo: str, policy: Any, cfg: Any) -> tuple[Accelerator | None, str]:
    """The first registered accelerator for ``algo`` that supports this case, and why the others
    (or all) do not."""
    reasons = []
    for acc in registered():
        if acc.algo != algo:
            continue
        unknown = unknown_fields(cfg, acc.fields)
        reason = f"does not know config field(s) {', '.join(unknown)}" if unknown else acc.supports(policy, cfg)
        if reason is None:
            return acc, ""
        reasons.append(f"{acc.name}: {reason}")
    return None, "; ".join(reasons) or f"no accelerator is registered for {algo}"


class Gradient:
    """A minibatch's gradient of ``loss``, accumulated into the parameters' ``.grad``.

    Autograd of ``loss`` unless ``accelerate`` and an accelerator supports the case; that one is
    self-checked against autograd at its first call and dropped on a mismatch.
    """

    def __init__(self, loss: LossFn, policy: Any, cfg: Any, accelerate: bool = False,
                 notice: Callable[[str], None] | None = None) -> None:
        self.loss, self.policy, self.cfg = loss, policy, cfg
        self.accelerator, self.reason = select(cfg.algo, policy, cfg) if accelerate else (None, "not asked for")
        self.checked = False
        self.check_result = ""
        self._notice = notice or (lambda line: print(line, file=sys.stderr))

    @property
    def path(self) -> str:
        """Which computation gives the gradients: ``autograd`` or the accelerator's name."""
        return "autograd" if self.accelerator is None else self.accelerator.name

    def describe(self) -> str:
        """One line for the start of a run."""
        where = f"{self.loss.__module__}.{self.loss.__name__}"
        if self.accelerator is None:
            return f"gradient: autograd of {where} (accelerator: {self.reason})"
        return f"gradient: {self.accelerator.name}, checked against autograd of {where} at the first update"

    def record(self) -> dict[str, str]:
        """What run.json keeps about the gradient path."""
        out = {"path": self.path, "loss": f"{self.loss.__module__}.{self.loss.__name__}"}
        if self.accelerator is None:
            out["accelerator"] = self.reason
        if self.check_result:
            out["self_check"] = self.check_result
        return out

    def resume(self, saved: dict[str, str]) -> None:
        """Carry a resumed run's self-check over: a run that fell back to autograd stays there."""
        result = saved.get("self_check", "")
        if result.startswith("failed") and self.accelerator is not None:
            self.reason = f"{self.accelerator.name} failed its self-check"
            self.accelerator = None
        if result:
            self.check_result, self.checked = result, True

    def autograd(self, batch: Any, progress: float) -> Metrics:
        loss, metrics = self.loss(self.policy, batch, self.cfg, progress)
        loss.backward()
        return metrics

    def __call__(self, batch: Any, progress: float) -> Metrics:
        acc = self.accelerator
        if acc is None:
            return self.autograd(batch, progress)
        if not self.checked:
            probe = _probe_batch(batch)
            return self._checked_call(lambda: acc.gradient(self.policy, batch, self.cfg, progress),
                                      lambda: self.autograd(batch, progress),
                                      (lambda: acc.gradient(self.policy, probe, self.cfg, progress),
                                       lambda: self.autograd(probe, progress)))
        metrics = acc.gradient(self.policy, batch, self.cfg, progress)
        return self.autograd(batch, progress) if metrics is None else metrics

    def from_rollout(self, rollout: Any, progress: float, reference: Callable[[], tuple[Metrics, float]]
                     ) -> tuple[Metrics, float]:
        """An algorithm's estimate and gradient from a whole rollout in one accelerated call, where
        the accelerator has one (``estimate_and_gradient``), self-checked like ``__call__``;
        ``reference()`` is the algorithm's own estimate then ``autograd``. Returns (metrics, the
        explained variance of the value targets by V(s))."""
        fused = getattr(self.accelerator, "estimate_and_gradient", None)
        if fused is None:
            return reference()

        def fast() -> tuple[Metrics, float] | None:
            return fused(self.policy, rollout, self.cfg, progress)

        if not self.checked:
            return self._checked_call(fast, reference, (fast, reference))
        got = fast()
        return reference() if got is None else got

    def _checked_call(self, fast: Callable[[], Any], reference: Callable[[], Any],
                      probe: tuple[Callable[[], Any], Callable[[], Any]]) -> Any:
        """Run ``fast`` and ``reference`` (each accumulating gradients and returning the metrics, or a
        tuple whose first item they are) from the same gradients. Where they agree, leave ``fast``'s
        gradients and return its result; where not, drop the accelerator and keep the reference's.

        They are first compared at a generic point, ``probe`` (the same pair on a copy of the
        minibatch whose old log-probabilities are shifted) with every parameter moved by a fixed
        random amount, then put back: at the first minibatch of a run the policy is its own old
        policy (r = 1) and nearly uniform, where the gradient of a term on the ratio or of an
        entropy bonus vanishes, so an edit adding one would pass a check there alone."""
        params = [p for p in self.policy.parameters() if p.requires_grad]
        before = [None if p.grad is None else p.grad.clone() for p in params]
        problems: list[str] = []
        saved = [p.detach().clone() for p in params]
        noise = torch.Generator().manual_seed(0)  # its own stream: the run's draws are not touched
        with torch.no_grad():
            for p in params:
                p.add_(0.1 * torch.randn(p.shape, generator=noise, dtype=p.dtype).to(p.device))
        try:
            compared = self._compare(*probe, params, before)
        finally:
            with torch.no_grad():
                for p, s in zip(params, saved):
                    p.copy_(s)
            _restore_grads(params, before)
        probe_rel = None
        if compared is not None:
            problems += [f"{line} (at a perturbed point)" for line in compared[0]]
            probe_rel = compared[4]
        compared = self._compare(fast, reference, params, before)
        if compared is None:  # it could not run on this call: try again at the next
            return reference()
        real_problems, got, want, got_grads, rel = compared
        problems += real_problems
        self.checked = True
        assert self.accelerator is not None
        if problems:
            where = f"{self.loss.__module__}.{self.loss.__name__}"
            self.check_result = f"failed: {'; '.join(problems)}"
            self._notice(f"notice: {self.accelerator.name} disagrees with autograd of {where} at the first update "
                         f"({'; '.join(problems)}); continuing on autograd")
            self.reason = f"{self.accelerator.name} failed its self-check"
            self.accelerator = None
            return want
        at_probe = "" if probe_rel is None else f"; {probe_rel:.1e} at a perturbed point"
        self.check_result = f"passed (gradient within {rel:.1e} relative{at_probe})"  # checkpointed: a resume keeps it
        # the accelerator's own gradients go on, so that a run's trajectory does not depend on
        # which update was its first (a resumed run checks again)
        for p, g in zip(params, got_grads):
            if p.grad is None:
                p.grad = g
            else:
                p.grad.copy_(g)
        return got

    def _compare(self, fast: Callable[[], Any], reference: Callable[[], Any], params: list[torch.Tensor],
                 before: list[torch.Tensor | None]) -> tuple[list[str], Any, Any, list[torch.Tensor], float] | None:
        """``fast`` then ``reference`` from the gradients ``before``: (what differs, fast's result,
        the reference's, fast's gradients, their relative distance), the reference's gradients left
        in place; None where ``fast`` could not run."""
        got = fast()
        if got is None:
            return None
        got_metrics = got if isinstance(got, dict) else got[0]
        got_grads = [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in params]
        _restore_grads(params, before)
        want = reference()
        want_metrics = want if isinstance(want, dict) else want[0]
        refs = [(torch.zeros_like(p) if p.grad is None else p.grad - (0 if b is None else b)).double()
                for p, b in zip(params, before)]
        errors = [float((g.double() - (0 if b is None else b) - r).abs().max()) if r.numel() else 0.0
                  for g, b, r in zip(got_grads, before, refs)]
        scales = [float(r.abs().max()) if r.numel() else 0.0 for r in refs]
        # per tensor, against its largest entry (as the differential test holds the accelerators),
        # with a floor at a millionth of the largest entry anywhere for a tensor whose gradient
        # nearly cancels: a term that moves one network's gradient is seen beside another's larger one
        floor = 1e-2 * SELF_CHECK_RTOL * max(scales, default=0.0)
        rel = max((e / max(sc, floor, 1e-30) for e, sc in zip(errors, scales)), default=0.0)
        problems = []
        if not rel <= SELF_CHECK_RTOL:
            problems.append(f"gradient off by {rel:.2e} (relative, in its worst tensor)")
        if set(got_metrics) != set(want_metrics):
            problems.append(f"reports {sorted(got_metrics)} where loss() reports {sorted(want_metrics)}")
        else:
            for key, w in want_metrics.items():
                a, b_ = float(got_metrics[key]), float(w)
                if not abs(a - b_) <= 1e-3 * abs(b_) + 1e-5:
                    problems.append(f"{key} {a:.6g} where loss() gives {b_:.6g}")
        return problems, got, want, got_grads, rel


def _restore_grads(params: list[torch.Tensor], grads: list[torch.Tensor | None]) -> None:
    for p, g in zip(params, grads):
        if g is None:
            p.grad = None
        else:
            p.grad.copy_(g)  # type: ignore[union-attr]


def _probe_batch(batch: Any) -> Any:
    """A copy of a minibatch whose old log-probabilities (where it has them) are shifted by a fixed
    random amount, so that the ratio pi / pi_old is not 1 where the probe evaluates the loss."""
    old = getattr(batch, "log_probs", None)
    if not isinstance(old, torch.Tensor) or not is_dataclass(batch) or isinstance(batch, type):
        return batch
    shift = 0.3 * torch.randn(old.shape, generator=torch.Generator().manual_seed(1), dtype=old.dtype)
    return replace(batch, log_probs=old + shift.to(old.device))

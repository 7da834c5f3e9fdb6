"""One PPO minibatch gradient, each way ascent can compute it, and what a seed axis would cost:

    python benchmarks/minibatch_step.py                 # 512 samples: the CartPole preset's minibatch
    python benchmarks/minibatch_step.py --seeds 16 --threads 2

Per seed and per minibatch, on the same data and the same 64-64 tanh actor-critic (CartPole's
shapes), one torch thread unless ``--threads``:

- ``autograd``: ``ppo.loss`` differentiated by autograd, the run's path wherever no accelerator
  claims the case (``Gradient(..., accelerate=False)``);
- ``accelerator``: the registered compiled step that claims PPO's Categorical MLP
  (``Gradient(..., accelerate=True)``), the default path of a CartPole run;
- ``vmap over K seeds``: ``ppo.loss`` with a seed axis, K stacked policies
  (``torch.func.stack_module_state`` + ``functional_call`` + ``vmap``), one backward of the sum of
  the K losses; the time is divided by K;
- ``K accelerator calls``: the compiled step once per seed, K policies in one process.

The optimiser step is left out of every variant (the same flat Adam in each). Variants alternate
(``--rounds`` rounds of ``--steps`` minibatches); the table gives medians and appends to
benchmarks/results/minibatch_step.md. Where the seed-axis rows are not faster per seed than the
single ones, a batched multi-seed trainer can only save the rollout's per-seed overhead, not the
update's arithmetic.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from ascent.accel import Gradient
from ascent.algos import ppo
from ascent.algos.common import Batch
from ascent.config import PPOConfig
from ascent.distributions import ActionSpec
from ascent.policy import ActorCritic


def make_batch(n: int, gen: torch.Generator) -> Batch:
    return Batch(torch.randn(n, 4, generator=gen), torch.randint(0, 2, (n,), generator=gen),
                 torch.full((n,), -0.69), torch.randn(n, generator=gen), torch.randn(n, generator=gen),
                 torch.randn(n, generator=gen))


class _LossOf(nn.Module):
    """``ppo.loss`` as a module's forward, so ``functional_call`` can swap the policy's parameters."""

    def __init__(self, policy: ActorCritic, cfg: PPOConfig) -> None:
        super().__init__()
        self.policy, self.cfg = policy, cfg

    def forward(self, *fields: torch.Tensor) -> torch.Tensor:
        return ppo.loss(self.policy, Batch(*fields), self.cfg)[0]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--seeds", type=int, default=16, help="K for the seed-axis rows")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    k = args.seeds
    cfg = PPOConfig(env_id="CartPole-v1", minibatch_size=args.batch, ent_coef=0.01, max_grad_norm=0.5)
    gen = torch.Generator().manual_seed(0)
    policies = []
    for s in range(k):
        torch.manual_seed(s)
        policies.append(ActorCritic(4, ActionSpec("discrete", 2)))
    batches = [make_batch(args.batch, gen) for _ in range(k)]

    # the flat optimiser buffer the accelerator needs (its step is not timed)
    optimizers = [ppo.make_optimizers(p, cfg)["all"] for p in policies]
    plain = Gradient(ppo.loss, policies[0], cfg, accelerate=False)
    fast = [Gradient(ppo.loss, p, cfg, accelerate=True, notice=print) for p in policies]
    if fast[0].accelerator is None:
        raise SystemExit(f"no accelerator claims this case here: {fast[0].reason}")
    for g, b in zip(fast, batches):
        g(b, 0.0)  # the self-check, before any timing

    params, buffers = torch.func.stack_module_state(policies)  # type: ignore[arg-type]
    stacked = {f"policy.{name}": t for name, t in {**params, **buffers}.items()}
    leaves = list(params.values())
    shell = _LossOf(copy.deepcopy(policies[0]), cfg)
    fields = [torch.stack([getattr(b, f) for b in batches]) for f in
              ("obs", "actions", "log_probs", "advantages", "returns", "values")]

    def one_loss(state: dict[str, torch.Tensor], *data: torch.Tensor) -> torch.Tensor:
        return torch.func.functional_call(shell, state, data)

    losses = torch.func.vmap(one_loss)

    def vmapped() -> None:
        torch.autograd.grad(losses(stacked, *fields).sum(), leaves)

    def zero(opts: list[torch.optim.Optimizer]) -> None:
        for opt in opts:  # in place: the accelerator writes into the flat optimiser's gradient buffer
            opt.zero_grad(set_to_none=False)

    variants: dict[str, tuple[Callable[[], None], int]] = {
        "autograd (one seed)": (lambda: (zero(optimizers[:1]), plain(batches[0], 0.0)), 1),
        f"accelerator: {fast[0].path} (one seed)": (lambda: (zero(optimizers[:1]), fast[0](batches[0], 0.0)), 1),
        f"vmap of ppo.loss over {k} seeds, per seed": (vmapped, k),
        f"{k} accelerator calls, per seed": (lambda: (zero(optimizers), [g(b, 0.0) for g, b in zip(fast, batches)]), k),
    }
    for run, _ in variants.values():  # warm up
        run()
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.rounds):
        for name, (run, per) in variants.items():
            t = time.perf_counter()
            for _ in range(args.steps):
                run()
            times[name].append((time.perf_counter() - t) / args.steps / per * 1e6)
    cmd = f"python benchmarks/minibatch_step.py --batch {args.batch} --seeds {k} --threads {args.threads}"
    lines = [f"## {time.strftime('%Y-%m-%d')}: one PPO minibatch gradient of {args.batch} samples, 64-64 tanh "
             f"actor-critic, {args.threads} torch thread(s) — `{cmd}`", "",
             "| variant | µs per seed per minibatch (median of rounds) |", "|---|---|"]
    for name, ts in times.items():
        lines.append(f"| {name} | {statistics.median(ts):,.0f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    with open(Path(__file__).parent / "results" / "minibatch_step.md", "a") as f:
        f.write("\n" + text)


if __name__ == "__main__":
    main()

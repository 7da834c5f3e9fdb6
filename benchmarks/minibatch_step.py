"""One PPO minibatch step, five ways, on the same data and the same 2x64 actor-critic:

    python benchmarks/minibatch_step.py                # 256 samples, CartPole's shapes
    python benchmarks/minibatch_step.py --batch 512 --no-compile

- ``torch.optim + autograd``: the loss composed from ``ascent.losses``, ``backward()``, torch's
  ``clip_grad_norm_`` and fused ``Adam`` (how ascent's PPO update worked before the flat optimisers);
- ``flat + autograd``: the same loss and backward, ``ascent.optim.FlatAdam`` and its clipping;
- ``flat + closed form, tensor code``: ascent's PPO update (``ascent.algos.ppo.update``, ``--steps``
  epochs of one whole-batch minibatch) with the compiled kernels off (``ASCENT_KERNELS=0``):
  ``evaluate_actions_vjp`` on the stacked actor-critic and the ``*_grad`` losses;
- ``compiled kernel``: the same update as it runs by default, the whole gradient in one call of
  ``ascent.kernels`` and the flat Adam step and clipping in one pass each;
- ``flat + torch.compile``: the autograd loss compiled by ``torch.compile`` (compile time reported
  separately), with the flat optimiser.

Each variant runs in an alternating round-robin (``--rounds`` rounds of ``--steps`` steps); the
table gives the median µs per step and writes benchmarks/results/minibatch_step.md. One thread.
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch

from ascent.algos import ppo
from ascent.algos.common import Batch, clip_grads, normalize
from ascent.config import PPOConfig
from ascent.distributions import ActionSpec
from ascent.losses import approx_kl, clipped_surrogate_loss, value_loss
from ascent.optim import FlatAdam
from ascent.policy import ActorCritic


def make_data(batch: int) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    return {"obs": torch.randn(batch, 4, generator=gen), "actions": torch.randint(0, 2, (batch,), generator=gen),
            "old_log_probs": torch.full((batch,), -0.69), "advantages": torch.randn(batch, generator=gen),
            "returns": torch.randn(batch, generator=gen), "values": torch.randn(batch, generator=gen)}


def autograd_step(policy: ActorCritic, opt: torch.optim.Optimizer, d: dict, loss_fn: Callable | None = None) -> None:
    loss, _ = (loss_fn or autograd_loss)(policy, d)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    clip_grads(opt, 0.5)
    opt.step()


def autograd_loss(policy: ActorCritic, d: dict) -> tuple[torch.Tensor, torch.Tensor]:
    adv = normalize(d["advantages"])
    log_probs, entropy, values = policy.evaluate_actions(d["obs"], d["actions"])
    assert values is not None
    pg, ratio = clipped_surrogate_loss(log_probs, d["old_log_probs"], adv, 0.2)
    vf = value_loss(values, d["returns"], d["values"], 0.0)
    metrics = torch.stack([pg.detach(), vf.detach(), entropy.mean().detach(),
                           approx_kl((log_probs - d["old_log_probs"]).detach()),
                           ((ratio.detach() - 1).abs() > 0.2).float().mean()])
    return pg + 0.5 * vf, metrics


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--no-compile", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    base = ActorCritic(4, ActionSpec("discrete", 2))
    d = make_data(args.batch)
    # each variant runs ``args.steps`` minibatch steps per call
    variants: dict[str, Callable[[], None]] = {}

    def repeat(step: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            for _ in range(args.steps):
                step()
        return run

    p1 = copy.deepcopy(base)
    o1 = torch.optim.Adam(p1.parameters(), lr=1e-3, eps=1e-5, fused=True)
    variants["torch.optim + autograd"] = repeat(lambda: autograd_step(p1, o1, d))
    p2 = copy.deepcopy(base)
    o2 = FlatAdam(p2.parameters(), lr=1e-3, eps=1e-5)
    variants["flat + autograd"] = repeat(lambda: autograd_step(p2, o2, d))
    # the same loss terms as autograd_loss: clip 0.2, vf_coef 0.5, no entropy bonus, clip at 0.5
    cfg = PPOConfig(env_id="CartPole-v1", epochs=args.steps, minibatch_size=args.batch, lr=1e-3, clip_range=0.2,
                    vf_coef=0.5, ent_coef=0.0, max_grad_norm=0.5, anneal_lr=False, anneal_clip=False)
    batch = Batch(d["obs"], d["actions"], d["old_log_probs"], d["advantages"], d["returns"], d["values"])
    p3 = copy.deepcopy(base)
    os.environ["ASCENT_KERNELS"] = "0"  # read when the optimiser is made and at each update
    opts3 = ppo.make_optimizers(p3, cfg)
    del os.environ["ASCENT_KERNELS"]

    def tensor_code() -> None:
        os.environ["ASCENT_KERNELS"] = "0"
        try:
            ppo.update(p3, opts3, batch, cfg, 0.0)
        finally:
            del os.environ["ASCENT_KERNELS"]

    variants["flat + closed form, tensor code"] = tensor_code
    p5 = copy.deepcopy(base)
    opts5 = ppo.make_optimizers(p5, cfg)
    if p5.step_kernel() is None:
        raise SystemExit("the compiled kernel is not available here (no C compiler?): see ascent.kernels")
    variants["compiled kernel (ascent's ppo.update)"] = lambda: ppo.update(p5, opts5, batch, cfg, 0.0)
    compile_s = None
    if not args.no_compile:
        p4 = copy.deepcopy(base)
        o4 = FlatAdam(p4.parameters(), lr=1e-3, eps=1e-5)
        compiled = torch.compile(autograd_loss)
        t = time.perf_counter()
        autograd_step(p4, o4, d, compiled)
        compile_s = time.perf_counter() - t
        variants["flat + torch.compile"] = repeat(lambda: autograd_step(p4, o4, d, compiled))
    for f in variants.values():  # warm up
        f()
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(args.rounds):
        for name, f in variants.items():
            t = time.perf_counter()
            f()
            times[name].append((time.perf_counter() - t) / args.steps * 1e6)
    ref = statistics.median(times["torch.optim + autograd"])
    cmd = f"python benchmarks/minibatch_step.py --batch {args.batch}" + (" --no-compile" if args.no_compile else "")
    lines = [f"One PPO minibatch step of {args.batch} samples, 2x64 actor-critic, one thread — `{cmd}`", "",
             "| variant | µs per step (median of rounds) | speed-up vs torch.optim + autograd |", "|---|---|---|"]
    for name, ts in times.items():
        med = statistics.median(ts)
        lines.append(f"| {name} | {med:,.0f} | {ref / med:.2f}× |")
    if compile_s is not None:
        lines += ["", f"torch.compile's first call (compile): {compile_s:.1f} s"]
    text = "\n".join(lines) + "\n"
    print(text)
    with open(Path(__file__).parent / "results" / "minibatch_step.md", "a") as f:
        f.write(text + "\n")


if __name__ == "__main__":
    main()

"""How fast Atari PPO could train here if everything but the Nature CNN's own arithmetic were free.

    python benchmarks/atari_bound.py --repeats 15

At the zoo's Atari PPO settings (8 envs x 128 steps, 4 epochs of 256-sample minibatches) one update
of 1,024 env steps runs the CNN forward 128 times on 8 frames (the rollout) and forward and backward
16 times on 256 frames (the epochs). This times exactly those calls on ascent's own ``ImageEncoder``
(channels-last, one torch thread), counts their floating-point work from the layer shapes, and
prints: the achieved GFLOP/s and its share of one core's fp32 FMA peak (from the clock and the
vector width), and the steps/s ascent could reach if collection, the env processes, the heads,
the loss and the optimiser cost nothing. SB3's and ascent's whole training steps/s are measured in
the same run (``atari_throughput.py``'s, one torch thread each), so the bound divided by SB3's
is the most any change outside the convolutions can give at the same arithmetic. Also timed, for
reference: the same forward and backward under bfloat16 autocast, which is other arithmetic and
not what either trainer runs. Then the same bound with the update's forward and backward on
torch's default threads (every core: the envs wait during the update), as ascent's preset runs
it, against SB3 at torch's default too. The tables are appended to
benchmarks/results/atari_throughput.md.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from atari_throughput import TORCH_DEFAULT_THREADS, run_ascent, run_sb3
from host import describe as describe_host

from ascent.networks import ImageEncoder


def conv_flops(encoder: ImageEncoder, frames: int) -> tuple[float, float]:
    """Multiply-adds x 2 of one forward pass over ``frames`` frames, and of the backward pass (the
    gradients of the weights everywhere, of the inputs everywhere but the first layer)."""
    forward = backward = 0.0
    x = torch.zeros(1, *encoder.shape)  # (C, H, W)
    layers = [m for m in encoder.convs if isinstance(m, torch.nn.Conv2d)]
    for i, layer in enumerate(layers):
        x = layer(x)
        macs = x.numel() * layer.in_channels * layer.kernel_size[0] * layer.kernel_size[1]
        forward += 2 * macs
        backward += 2 * macs * (1 if i == 0 else 2)
    linear = encoder.project[0]
    forward += 2 * linear.in_features * linear.out_features
    backward += 4 * linear.in_features * linear.out_features
    return forward * frames, backward * frames


def clock_ghz() -> float:
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []:
        if line.startswith("cpu MHz"):
            return float(line.partition(":")[2]) / 1000
    return 2.5


def median_seconds(fn, repeats: int) -> float:  # type: ignore[no-untyped-def]
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--ghz", type=float, default=clock_ghz(), help="the core's clock (default: /proc/cpuinfo's)")
    ap.add_argument("--flops-per-cycle", type=int, default=32,
                    help="fp32 FLOPs a core retires per cycle (AVX2 with two FMA pipes: 2 x 8 x 2 = 32)")
    ap.add_argument("--env", default="ALE/Pong-v5")
    ap.add_argument("--steps", type=int, default=8192, help="steps of each whole training run timed")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    encoder = ImageEncoder((4, 84, 84), layout="CHW")  # the frame stack, as the Atari env gives it
    params = list(encoder.parameters())
    minibatch = torch.randint(0, 256, (256, 84 * 84 * 4), dtype=torch.uint8).float()
    rollout = minibatch[:8].clone()

    def train_step() -> None:
        encoder(minibatch).sum().backward()
        for p in params:
            p.grad = None

    def act_step() -> None:
        with torch.no_grad():
            encoder(rollout)

    def bf16_step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            features = encoder(minibatch)
        features.float().sum().backward()
        for p in params:
            p.grad = None

    train_s = median_seconds(train_step, args.repeats)
    bf16_s = median_seconds(bf16_step, args.repeats)
    many = TORCH_DEFAULT_THREADS
    torch.set_num_threads(many)  # the update with every core, as ascent's preset runs it (update_threads = -1)
    train_many_s = median_seconds(train_step, args.repeats)
    torch.set_num_threads(1)
    sb3 = run_sb3(args.env, args.steps, 0)
    sb3_many = run_sb3(args.env, args.steps, 0, threads=many)
    ours = run_ascent(args.env, args.steps, 0)
    act_s = median_seconds(act_step, args.repeats * 4)
    fwd, bwd = conv_flops(encoder, 256)
    act_fwd, _ = conv_flops(encoder, 8)
    gflops = (fwd + bwd) / train_s / 1e9
    peak = args.ghz * args.flops_per_cycle
    per_update = 16 * train_s + 128 * act_s
    bound = 1024 / per_update
    bound_many = 1024 / (16 * train_many_s + 128 * act_s)  # the rollout's forwards stay on one thread
    text = (f"\n## {time.strftime('%Y-%m-%d %H:%M')} — the Nature CNN's arithmetic alone, one thread, {describe_host()}\n\n"
            "`python benchmarks/atari_bound.py`\n\n"
            "| 256 frames fwd+bwd | 8 frames fwd | GFLOP/s (fwd+bwd) | share of one core's fp32 peak | "
            "CNN s per 1,024-step update | steps/s bound | SB3 steps/s | ascent steps/s | bound / SB3 | "
            "256 frames fwd+bwd, bf16 autocast |\n|---|---|---|---|---|---|---|---|---|---|\n"
            f"| {train_s * 1e3:.0f} ms | {act_s * 1e3:.1f} ms | {gflops:.0f} | {gflops / peak:.0%} of {peak:.0f} | "
            f"{per_update:.2f} | {bound:.0f} | {sb3:.0f} | {ours:.0f} | **{bound / sb3:.2f}×** | {bf16_s * 1e3:.0f} ms |\n\n"
            f"Work per update: 16 x {(fwd + bwd) / 1e9:.1f} GFLOP (epochs) + 128 x {act_fwd / 1e9:.3f} GFLOP (rollout).\n\n"
            f"With the update on {many} threads (torch's default; ascent's preset, update_threads = -1):\n\n"
            f"| 256 frames fwd+bwd, {many} threads | steps/s bound | SB3 steps/s, {many} threads | bound / faster SB3 |\n"
            "|---|---|---|---|\n"
            f"| {train_many_s * 1e3:.0f} ms | {bound_many:.0f} | {sb3_many:.0f} | **{bound_many / max(sb3, sb3_many):.2f}×** |\n")
    print(text)
    with open(Path(__file__).parent / "results" / "atari_throughput.md", "a") as f:
        f.write(text)


if __name__ == "__main__":
    main()

"""Where one training iteration spends its time: env stepping, the policy in the collector,
value/advantage estimation, the update, and the loop's own bookkeeping (logging, progress).

    python benchmarks/profile_ppo.py                         # PPO, CartPole-v1 preset
    python benchmarks/profile_ppo.py --compare /path/to/older/checkout
    python benchmarks/profile_ppo.py --pyinstrument profile.txt

Runs ``ascent.train`` unchanged with timers wrapped around the env's ``step`` and ``step_into``,
the collector's ``collect``, ``add_values``, the algorithm's ``estimate`` and ``update``; the rest
of the wall time is the loop's bookkeeping. With ``--compare`` it alternates the given checkout and this one
in subprocesses (``--repeats`` times each) and prints both breakdowns, medians, and the ratio;
results go to benchmarks/results/profile.md. ``--pyinstrument`` writes a sampling profile of one
run instead (``pip install pyinstrument``).
"""

from __future__ import annotations

import argparse
import importlib
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PHASES = ("env step", "policy in collector", "add_values", "estimate", "update", "loop bookkeeping")


def measure(algo: str, env_id: str, steps: int, sets: dict) -> dict:
    import torch

    import ascent
    from ascent.envs.gym_adapter import GymnasiumVecEnv
    from ascent.envs.native import CartPoleTorch
    from ascent.rollout import Collector

    train_mod = importlib.import_module("ascent.train")  # the module; ``ascent.train`` is the function
    torch.set_num_threads(1)
    spent = dict.fromkeys(("env", "collect", "add_values", "estimate", "update"), 0.0)

    depth = dict.fromkeys(spent, 0)

    def timed(key, fn):
        def wrapper(*a, **k):
            depth[key] += 1  # a timed call inside another of the same phase (step -> step_into) counts once
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                depth[key] -= 1
                if depth[key] == 0:
                    spent[key] += time.perf_counter() - t
        return wrapper

    for cls in {GymnasiumVecEnv, CartPoleTorch, *CartPoleTorch.__mro__[1:-1]}:
        for name in ("step", "step_into"):  # step_into: the collector's NumPy-buffer path
            if name in vars(cls):
                setattr(cls, name, timed("env", vars(cls)[name]))
    Collector.collect = timed("collect", Collector.collect)
    Collector.collect_episodes = timed("collect", Collector.collect_episodes)
    train_mod.add_values = timed("add_values", train_mod.add_values)
    module = train_mod.ALGORITHMS[algo]
    module.estimate = timed("estimate", module.estimate)
    module.update = timed("update", module.update)
    if hasattr(module, "update_from_rollout"):  # estimate and update in one call (A2C's compiled step)
        module.update_from_rollout = timed("update", module.update_from_rollout)
    with tempfile.TemporaryDirectory() as tmp:
        run = ascent.train(algo, env_id, steps=steps, target=float("inf"), out=Path(tmp) / "r", progress=False,
                           overrides=sets)
    total = run.train_seconds
    per_it = {
        "env step": spent["env"], "policy in collector": spent["collect"] - spent["env"],
        "add_values": spent["add_values"], "estimate": spent["estimate"], "update": spent["update"],
    }
    per_it["loop bookkeeping"] = total - sum(per_it.values())
    return {"updates": run.updates, "steps": run.steps, "seconds": total, "ascent": ascent.__file__,
            "ms per iteration": {k: 1e3 * v / run.updates for k, v in per_it.items()}}


def _child(root: Path, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, __file__, "--child", "--algo", args.algo, "--env", args.env, "--steps", str(args.steps),
           *sum((["--set", s] for s in args.set), [])]
    env = {"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"}
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True, cwd=root)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--algo", default="ppo")
    ap.add_argument("--env", default="CartPole-v1")
    ap.add_argument("--steps", type=int, default=20_480)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--compare", type=Path, help="another ascent checkout to measure alternately")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pyinstrument", type=Path)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    sets = dict(s.split("=", 1) for s in args.set)
    if args.child:
        print(json.dumps(measure(args.algo, args.env, args.steps, sets)))
        return
    if args.pyinstrument:
        from pyinstrument import Profiler

        with Profiler() as prof:
            result = measure(args.algo, args.env, args.steps, sets)
        args.pyinstrument.write_text(prof.output_text(unicode=False, color=False, show_all=False))
        print(json.dumps(result, indent=1))
        return
    roots = ([("before", args.compare.resolve())] if args.compare else []) + [("this checkout", ROOT)]
    results: dict[str, list[dict]] = {name: [] for name, _ in roots}
    for _ in range(args.repeats):
        for name, root in roots:
            results[name].append(_child(root, args))
    lines = [f"| phase | {' | '.join(n + ' (ms / iteration)' for n, _ in roots)} |",
             "|---|" + "---|" * len(roots)]
    med = {n: {p: statistics.median(r["ms per iteration"][p] for r in rs) for p in PHASES} for n, rs in results.items()}
    for p in PHASES:
        lines.append(f"| {p} | " + " | ".join(f"{med[n][p]:.2f}" for n, _ in roots) + " |")
    sps = {n: statistics.median(r["steps"] / r["seconds"] for r in rs) for n, rs in results.items()}
    lines.append("| **training steps/s** | " + " | ".join(f"**{sps[n]:,.0f}**" for n, _ in roots) + " |")
    cmd = (f"python benchmarks/profile_ppo.py --algo {args.algo} --env {args.env} --steps {args.steps}"
           + "".join(f" --set {s}" for s in args.set) + (" --compare BEFORE_CHECKOUT" if args.compare else ""))
    text = f"Command: `{cmd}` (median of {args.repeats}, alternating)\n\n" + "\n".join(lines)
    if args.compare:
        text += f"\n\nSpeed-up, this checkout / before: **{sps['this checkout'] / sps['before']:.2f}×**"
    print(text)
    with open(ROOT / "benchmarks" / "results" / "profile.md", "a") as f:
        f.write(text + "\n\n")


if __name__ == "__main__":
    main()

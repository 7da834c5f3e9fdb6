"""The sequence estimators on a text task from one warm-up checkpoint: held-out exact match against
samples and wall time.

    python benchmarks/text_estimators.py --task addition --updates 1500 --seeds 1

For each seed, one model is warmed up on the task's answers (``warmup_steps``), and every
estimator (REINFORCE without a baseline, with a moving average, with a learned value; RLOO; GRPO)
trains a copy of it with the same prompts per update and samples per prompt. Reported: held-out
exact match at the start and the end, the best reached, and the training seconds to reach 50%
and 80%. Appends to benchmarks/results/text_estimators.md; the curves go to
benchmarks/results/text_estimators.png (another task: text_estimators-TASK.png).
"""

from __future__ import annotations

import argparse
import csv
import random
import statistics
import tempfile
import time
from pathlib import Path

import torch

from ascent.text import (
    ESTIMATORS,
    TASKS,
    CharTokenizer,
    TextConfig,
    TinyCausalLM,
    accuracy,
    load_text_model,
    supervised_warmup,
    train_text,
)

HERE = Path(__file__).resolve().parent


def _first(rows: list[dict], level: float) -> float | None:
    return next((float(r["time"]) for r in rows if float(r["eval/accuracy"]) >= level), None)


def draw(curves: dict[str, list[list[dict]]], title: str, path: Path) -> None:
    """Held-out exact match against completions sampled and against seconds, every estimator's
    runs (the rows of their updates.csv) in one colour."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_n, ax_t) = plt.subplots(1, 2, figsize=(11, 4))
    for i, (name, runs) in enumerate(curves.items()):
        for k, rows in enumerate(runs):
            samples = [int(r["samples"]) for r in rows]
            acc = [float(r["eval/accuracy"]) for r in rows]
            secs = [float(r["time"]) for r in rows]
            ax_n.plot(samples, acc, color=f"C{i}", lw=1, label=name if k == 0 else None)
            ax_t.plot(secs, acc, color=f"C{i}", lw=1, label=name if k == 0 else None)
    ax_n.set(xlabel="sampled completions", ylabel="held-out exact match", title=f"{title}, one warm-up per seed")
    ax_t.set(xlabel="training seconds", ylabel="held-out exact match")
    for ax in (ax_n, ax_t):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="addition", choices=sorted(TASKS))
    ap.add_argument("--updates", type=int, default=1500)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--warmup-steps", type=int, default=TextConfig.warmup_steps, help="the warm-up's most steps")
    ap.add_argument("--warmup-until", type=float, default=TextConfig.warmup_until,
                    help="end the warm-up at this exact match on training prompts (0: all its steps)")
    ap.add_argument("--estimators", nargs="+", default=list(ESTIMATORS))
    ap.add_argument("--stop-at", type=float, default=0.0, help="stop a run once its held-out exact match reaches this")
    ap.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. first-seed + seeds - 1")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a TextConfig field for every estimator, e.g. --set group=16")
    args = ap.parse_args()
    overrides = {}
    for item in args.set:
        key, value = item.split("=", 1)
        kind = type(getattr(TextConfig, key))
        overrides[key] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
    torch.set_num_threads(1)
    task = TASKS[args.task]()
    tok = CharTokenizer(task.alphabet)
    curves: dict[str, list[list[dict]]] = {e: [] for e in args.estimators}
    table = []
    tmp = Path(tempfile.mkdtemp())
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        torch.manual_seed(seed)
        init = TinyCausalLM(tok.vocab_size, max_len=24)
        warm = supervised_warmup(init, tok, task, args.warmup_steps, seed=seed, until=args.warmup_until)
        print(f"seed {seed}: warm-up {warm} steps", flush=True)
        for name in args.estimators:
            cfg = TextConfig.for_estimator(name, **{"task": args.task, "updates": args.updates, "seed": seed,
                                                    "eval_every": 25, "stop_at_accuracy": args.stop_at, **overrides})
            result = train_text(cfg, tmp / f"{name}-s{seed}", init=init)
            with open(tmp / f"{name}-s{seed}" / "updates.csv") as f:
                rows = list(csv.DictReader(f))
            curves[name].append(rows)
            best = max(float(r["eval/accuracy"]) for r in rows)
            t50, t80, t95 = _first(rows, 0.5), _first(rows, 0.8), _first(rows, 0.95)
            # the final model on training prompts too: a gap to held-out is generalisation, not optimisation
            model, *_ = load_text_model(tmp / f"{name}-s{seed}")
            seen = accuracy(model, tok, task, [p for p, _ in task.batch(200, random.Random(20_000 + seed))])
            table.append((name, seed, result["accuracy_before"], result["accuracy"], best, t50, t80, t95,
                          result["seconds"], seen))
            print(f"{name} seed {seed}: {result['accuracy_before']:.1%} -> {result['accuracy']:.1%} (best {best:.1%}) "
                  f"in {result['seconds']:.0f} s", flush=True)
    figure = "text_estimators.png" if args.task == "addition" else f"text_estimators-{args.task}.png"
    if overrides:  # a changed setting draws beside the default settings' figure, not over it
        figure = figure.replace(".png", "-set.png")
    draw(curves, task.name, HERE / "results" / figure)

    def fmt(x: float | None) -> str:
        return "—" if x is None else f"{x:.0f}"

    lines = [f"\n## {time.strftime('%Y-%m-%d %H:%M')} — {task.name}, {args.updates} updates of "
             f"{overrides.get('prompts', TextConfig.prompts)} prompts x {overrides.get('group', TextConfig.group)}, "
             f"warm-up to {args.warmup_until:.0%} (at most {args.warmup_steps} steps), {args.seeds} seed(s)\n",
             f"`python benchmarks/text_estimators.py --task {args.task} --updates {args.updates} --seeds {args.seeds} "
             f"--warmup-steps {args.warmup_steps} --warmup-until {args.warmup_until} --estimators {' '.join(args.estimators)}"
             f"{f' --stop-at {args.stop_at}' if args.stop_at else ''}"
             f"{f' --first-seed {args.first_seed}' if args.first_seed else ''}"
             f"{''.join(f' --set {x}' for x in args.set)}`\n",
             "| estimator | seed | exact match at start | at end | best | s to 50% | s to 80% | s to 95% | training s "
             "| at end, training prompts |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, seed, a0, a1, best, t50, t80, t95, secs, seen in table:
        lines.append(f"| {name} | {seed} | {a0:.1%} | {a1:.1%} | {best:.1%} | {fmt(t50)} | {fmt(t80)} | {fmt(t95)} | "
                     f"{secs:.0f} | {seen:.1%} |")
    finals = {n: statistics.mean(r[3] for r in table if r[0] == n) for n in args.estimators}
    lines.append("\nmean final exact match: " + ", ".join(f"{n} {v:.1%}" for n, v in finals.items()))
    text = "\n".join(lines) + "\n"
    print(text)
    with open(HERE / "results" / "text_estimators.md", "a") as f:
        f.write(text)


if __name__ == "__main__":
    main()

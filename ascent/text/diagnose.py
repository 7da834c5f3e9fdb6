"""What each sequence estimator does to the gradient, at one policy and one sample budget.

At a fixed (warmed-up) policy, each estimator gives K independent gradient estimates from batches
of P prompts x G completions. Against a reference gradient from many more samples (RLOO, which is
unbiased, over ``reference_batches`` batches), this reports per estimator:

- ``variance``: E||g - mean(g)||^2, the trace of the estimate's covariance;
- ``snr``: ||mean(g)||^2 / variance, how much of one estimate is signal;
- ``cosine``: the mean cosine between one estimate and the reference gradient (1: each single
  batch points where the expected gradient does);
- ``bias_cosine``: the cosine between the estimator's mean and the reference (GRPO's std
  normalisation reweights prompts, so its expectation is not the gradient of E[R]).

Every estimate is the gradient of ``ascent.algos.sequence.loss`` with the estimator's advantages,
at ratio 1 and no KL (its first step), so the comparison is of the baselines alone. The policy is
the built-in transformer, or a local Hugging Face causal LM (``model_path``, as for training);
the estimates are kept as float64 vectors, at most ``reference_batches`` of them at once (3 x
``batches`` from ``diagnose_task``), so that many times 8 bytes per parameter must fit in memory.
"""

from __future__ import annotations

import copy
import random
from pathlib import Path
from typing import Any

import torch

from ascent.algos import sequence
from ascent.optim import adam
from ascent.text.model import CharTokenizer, TinyCausalLM, Tokenizer, sample_texts, token_log_probs
from ascent.text.tasks import Task
from ascent.text.train import TextConfig, _values, advantages

__all__ = ["gradient_statistics", "diagnose_task", "format_rows", "DIAGNOSED"]

DIAGNOSED = ("reinforce", "reinforce_ma", "reinforce_value", "rloo", "grpo")


def _batch(model: torch.nn.Module, tok: Tokenizer, task: Task, prompts: int, group: int, rng: random.Random,
           gen: torch.Generator) -> tuple[Any, torch.Tensor, list[str]]:
    pairs = task.batch(prompts, rng)
    texts_prompts = [p for p, _ in pairs]
    s, texts = sample_texts(model, tok, texts_prompts, group, task.max_new, 1.0, gen)
    rewards = torch.tensor([task.reward(texts_prompts[i // group], t) for i, t in enumerate(texts)])
    return s, rewards.reshape(prompts, group), texts_prompts


def _gradient(model: torch.nn.Module, s: Any, adv: torch.Tensor, norm: str, eos: int) -> torch.Tensor:
    params = [p for n, p in model.named_parameters() if not n.startswith("value_head")]
    lp = token_log_probs(model, s.tokens, s.prompt_len, eos)
    batch = sequence.SequenceBatch(s.mask, lp.detach(), lp.detach(), adv)
    loss, _ = sequence.loss(lp, batch, clip=0.0, kl_coef=0.0, norm=norm)
    grads = torch.autograd.grad(-loss, params)  # ascent direction: the gradient of J
    return torch.cat([g.reshape(-1) for g in grads]).double()


def _fit_value_head(model: Any, tok: Tokenizer, task: Task, prompts: int, group: int, steps: int,
                    rng: random.Random, gen: torch.Generator) -> None:
    """V(x) regressed on the rewards of fresh samples, the transformer frozen (only the head moves)."""
    opt = adam(model.value_head.parameters(), lr=1e-2)
    for _ in range(steps):
        s, rewards, _ = _batch(model, tok, task, prompts, group, rng, gen)
        with torch.no_grad():
            features = model.hidden(s.tokens[:, :s.prompt_len])[:, -1]
        loss = (model.value_head(features).squeeze(-1) - rewards.reshape(-1)).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def gradient_statistics(model: torch.nn.Module, task: Task, *, estimators: tuple[str, ...] = DIAGNOSED,
                        batches: int = 20, prompts: int = 8, group: int = 8, reference_batches: int = 60, seed: int = 0,
                        tok: Tokenizer | None = None) -> list[dict[str, Any]]:
    """One row per estimator: {"estimator", "variance", "snr", "cosine", "bias_cosine", "batches",
    "samples_per_batch"}, all at ``model``'s parameters (left unchanged); ``tok`` is the model's
    tokenizer (default: the built-in one over the task's characters)."""
    model = copy.deepcopy(model)
    tok = tok or CharTokenizer(task.alphabet)
    rng, gen = random.Random(seed), torch.Generator().manual_seed(seed)
    if "reinforce_value" in estimators:
        _fit_value_head(model, tok, task, prompts, group, max(10, 5 * batches), rng, gen)
    ref_cfg = TextConfig(estimator="rloo", group=max(group, 2))
    reference = torch.stack([_gradient(model, s, advantages(r, ref_cfg, {}, None), "sum", tok.EOS)
                             for s, r, _ in (_batch(model, tok, task, prompts, max(group, 2), rng, gen)
                                             for _ in range(reference_batches))]).mean(0)
    rows = []
    for name in estimators:
        cfg = TextConfig.for_estimator(name, group=group)
        state: dict[str, float] = {}
        grads = []
        for k in range(batches + (10 if name == "reinforce_ma" else 0)):  # the moving average warms up first
            s, rewards, _ = _batch(model, tok, task, prompts, group, rng, gen)
            with torch.no_grad():
                values = _values(model, s.tokens, s.prompt_len) if name == "reinforce_value" else None
            adv = advantages(rewards, cfg, state, values)
            if name == "reinforce_ma" and k < 10:
                continue
            grads.append(_gradient(model, s, adv, cfg.norm, tok.EOS))
        g = torch.stack(grads)
        mean = g.mean(0)
        variance = float((g - mean).square().sum(1).mean())
        cos = torch.nn.functional.cosine_similarity(g, reference[None], dim=1)
        rows.append({"estimator": name, "variance": variance, "snr": float(mean.square().sum()) / max(variance, 1e-30),
                     "cosine": float(cos.mean()),
                     "bias_cosine": float(torch.nn.functional.cosine_similarity(mean, reference, dim=0)),
                     "batches": batches, "samples_per_batch": prompts * group})
    return rows


def diagnose_task(task: Task, out: str | Path, *, warmup_steps: int = 600, batches: int = 20, prompts: int = 8,
                  group: int = 8, seed: int = 0, model_path: str = "") -> list[dict[str, Any]]:
    """``gradient_statistics`` at a model warmed up on ``task`` (the built-in transformer, or the
    local Hugging Face model ``model_path``), written to OUT/diagnostics.csv and
    OUT/diagnostics.png (SNR and cosine to the reference gradient per estimator)."""
    import csv

    from ascent.files import atomic_write
    from ascent.text.tasks import accuracy, supervised_warmup

    torch.manual_seed(seed)
    model: torch.nn.Module
    tok: Tokenizer
    if model_path:
        from ascent.text.hf import load_pretrained

        model, tok = load_pretrained(model_path)
    else:
        tok = CharTokenizer(task.alphabet)
        model = TinyCausalLM(tok.vocab_size, max_len=24)
    supervised_warmup(model, tok, task, warmup_steps, seed=seed)
    held = [p for p, _ in task.batch(200, random.Random(10_000 + seed), held_out=True)]
    success = accuracy(model, tok, task, held, greedy=False)
    rows = gradient_statistics(model, task, batches=batches, prompts=prompts, group=group, seed=seed,
                               reference_batches=max(3 * batches, 10), tok=tok)
    for row in rows:
        row["success_rate"] = success
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "diagnostics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_s, ax_c) = plt.subplots(1, 2, figsize=(10, 3.6))
    names = [r["estimator"] for r in rows]
    ax_s.bar(names, [r["snr"] for r in rows], color="tab:blue")
    ax_s.set(title=f"signal-to-noise of one batch ({prompts} prompts x {group})", ylabel="||E g||^2 / E||g - E g||^2")
    ax_c.bar(names, [r["cosine"] for r in rows], color="tab:orange")
    ax_c.set(title="cosine of one batch's gradient to the reference", ylabel="mean cosine", ylim=(0, 1))
    for ax in (ax_s, ax_c):
        ax.tick_params(axis="x", rotation=30)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"{task.name}: the same policy (sampled success {success:.0%}), the same samples per batch",
                 fontsize=10)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    plt.close(fig)
    atomic_write(out / "diagnostics.png", buffer.getvalue())
    return rows


def format_rows(rows: list[dict[str, Any]]) -> str:
    lines = [f"{'estimator':<16} {'variance':>10} {'SNR':>8} {'cosine':>7} {'mean vs ref':>11}"]
    for r in rows:
        lines.append(f"{r['estimator']:<16} {r['variance']:>10.3g} {r['snr']:>8.3f} {r['cosine']:>7.3f} "
                     f"{r['bias_cosine']:>11.3f}")
    return "\n".join(lines)

"""ascent's GRPO against TRL's ``GRPOTrainer`` on the same locally built model and task.

    pip install torch==2.13.0 && pip install -e . trl tokenizers   # TRL is not an ascent dependency
    python benchmarks/text_trl.py --seeds 1 --target 0.8 --minutes 15

One small GPT-2 (``transformers.GPT2LMHeadModel``: 2 layers, width 64, 4 heads, the size of
ascent's ``TinyCausalLM``) is built here over the addition task's characters, with a char-level
tokenizer made with ``tokenizers`` (one token per character, ``<pad>`` 0 and ``<eos>`` 1, the ids
of ``ascent.text.CharTokenizer``), so both trainers see the same token ids; nothing is downloaded.
It is warmed up once per seed with ``ascent.text.supervised_warmup`` on the task's own answers, and
each trainer trains a copy of that model with GRPO under the same settings: 16 prompts x 8
completions per step, 2 clipped epochs per batch (epsilon 0.2), KL 0.04 to the frozen warm-up
model, per-sequence means (TRL's ``loss_type="grpo"``, ascent's ``norm="sequence"``), Adam at a
constant 3e-4, gradient norm clipped at 1, temperature 1, completions of at most 4 tokens. Both
are scored by the same held-out exact match (greedy, the 200 prompts ascent's run holds out), every
10 batches of completions (20 of TRL's optimizer steps), and stop at ``--target`` (ascent also
after ``--updates``, TRL after ``--minutes`` of training). Reported: training seconds to the
target for each, and their ratio. Appends to benchmarks/results/text_trl.md.
"""

from __future__ import annotations

import argparse
import copy
import csv
import random
import sys
import tempfile
import time
from pathlib import Path

import torch

from ascent.text import TASKS, CharTokenizer, TextConfig, supervised_warmup, train_text
from ascent.text.hf import HFCausalLM
from ascent.text.tasks import accuracy

HERE = Path(__file__).resolve().parent
ITERATIONS = 2  # clipped steps per batch on both sides (TRL's num_iterations, ascent's epochs)


def check_cache(policy: HFCausalLM, prompts: list[list[int]]) -> None:
    """The cached sampler draws what the uncached one draws, with the same log-probs."""
    from ascent.text import sample

    plain = copy.copy(policy)
    plain.next_token_logits = None  # type: ignore[assignment,method-assign]  # getattr -> None: forward() per token
    a = sample(policy, prompts, 4, 5, generator=torch.Generator().manual_seed(0))
    b = sample(plain, prompts, 4, 5, generator=torch.Generator().manual_seed(0))
    if not (torch.equal(a.tokens, b.tokens) and torch.allclose(a.log_probs, b.log_probs, atol=1e-5)):
        raise SystemExit("the KV-cached sampler disagrees with the uncached one; not measuring")


def build(task_alphabet: str, seed: int) -> tuple[HFCausalLM, object]:
    from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers
    from transformers import GPT2Config, GPT2LMHeadModel, PreTrainedTokenizerFast

    vocab = {"<pad>": 0, "<eos>": 1, **{c: i + 2 for i, c in enumerate(task_alphabet)}}
    core = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<pad>"))
    core.pre_tokenizer = pre_tokenizers.Split(Regex("."), behavior="isolated")
    core.decoder = decoders.Fuse()
    hf_tok = PreTrainedTokenizerFast(tokenizer_object=core, pad_token="<pad>", eos_token="<eos>",
                                     padding_side="left")
    torch.manual_seed(seed)
    config = GPT2Config(vocab_size=len(vocab), n_positions=24, n_embd=64, n_layer=2, n_head=4, resid_pdrop=0.0,
                        embd_pdrop=0.0, attn_pdrop=0.0, bos_token_id=1, eos_token_id=1, pad_token_id=0)
    return HFCausalLM(GPT2LMHeadModel(config), CharTokenizer.PAD, CharTokenizer.EOS), hf_tok


def run_ascent(policy: HFCausalLM, seed: int, target: float, updates: int, out: Path
               ) -> tuple[float | None, float, int, float]:
    cfg = TextConfig.for_estimator("grpo", task="addition", updates=updates, seed=seed, eval_every=10,
                                   stop_at_accuracy=target, prompts=16, group=8, lr=3e-4, epochs=ITERATIONS,
                                   checkpoint_every=0)
    result = train_text(cfg, out, init=policy)
    with open(out / "updates.csv") as f:
        rows = list(csv.DictReader(f))
    reached = next((float(r["time"]) for r in rows if float(r["eval/accuracy"]) >= target), None)
    return reached, float(result["accuracy"]), int(rows[-1]["update"]), float(result["seconds"])


def run_trl(policy: HFCausalLM, hf_tok: object, seed: int, target: float, minutes: float, out: Path,
            held_out: list[str]) -> tuple[float | None, float, int, float]:
    from datasets import Dataset
    from transformers import TrainerCallback
    from trl import GRPOConfig, GRPOTrainer

    task = TASKS["addition"]()
    tok = CharTokenizer(task.alphabet)
    rng = random.Random(seed)
    prompts = [p for p, _ in task.batch(16 * 20_000, rng)]

    def reward(prompts: list[str], completions: list[str], **_: object) -> list[float]:
        return [task.correct(p, c) for p, c in zip(prompts, completions)]

    state = {"reached": None, "accuracy": 0.0, "steps": 0, "train_seconds": 0.0, "start": time.perf_counter()}

    class Evaluate(TrainerCallback):
        # the clock includes the evaluations, as ascent's does: the same function, as often per batch
        # of completions (TRL takes `num_iterations` = 2 optimizer steps on each batch, ascent's
        # `eval_every` counts batches)
        def on_step_end(self, args, trainer_state, control, **kwargs):  # type: ignore[no-untyped-def]
            state["steps"] = trainer_state.global_step
            due = trainer_state.global_step % (10 * ITERATIONS) == 0
            if due:
                was_training = policy.training
                policy.eval()
                state["accuracy"] = accuracy(policy, tok, task, held_out)
                policy.train(was_training)
            state["train_seconds"] = time.perf_counter() - state["start"]
            if due and state["accuracy"] >= target and state["reached"] is None:
                state["reached"] = state["train_seconds"]
                control.should_training_stop = True
            if state["train_seconds"] > minutes * 60:
                control.should_training_stop = True
            return control

    args = GRPOConfig(output_dir=str(out), use_cpu=True, bf16=False, report_to="none", save_strategy="no",
                      logging_steps=10_000, seed=seed, learning_rate=3e-4, lr_scheduler_type="constant",
                      warmup_steps=0, weight_decay=0.0, max_grad_norm=1.0, per_device_train_batch_size=128,
                      num_generations=8, gradient_accumulation_steps=1, num_iterations=ITERATIONS, epsilon=0.2, beta=0.04,
                      loss_type="grpo", scale_rewards="group", temperature=1.0, top_k=0, top_p=1.0,
                      max_completion_length=task.max_new, max_steps=20_000, dataloader_num_workers=0,
                      disable_tqdm=True)
    # TRL builds its reference model from a path: both copies load the warmed-up model saved there
    policy.lm.save_pretrained(out / "warm")
    trainer = GRPOTrainer(model=str(out / "warm"), reward_funcs=reward, args=args,
                          train_dataset=Dataset.from_dict({"prompt": prompts}), processing_class=hf_tok,
                          callbacks=[Evaluate()])
    # the model TRL trains, scored through the same wrapper
    policy = HFCausalLM(trainer.model, CharTokenizer.PAD, CharTokenizer.EOS)
    state["start"] = time.perf_counter()
    trainer.train()
    return state["reached"], state["accuracy"], state["steps"], state["train_seconds"]


def _seconds(reached: float | None) -> str:
    return "—" if reached is None else f"{reached:.0f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. first-seed + seeds - 1")
    ap.add_argument("--target", type=float, default=0.8)
    ap.add_argument("--minutes", type=float, default=15.0, help="TRL's training budget")
    ap.add_argument("--updates", type=int, default=4000, help="ascent's step budget")
    ap.add_argument("--warmup-steps", type=int, default=TextConfig.warmup_steps, help="the warm-up's most steps")
    ap.add_argument("--warmup-until", type=float, default=TextConfig.warmup_until,
                    help="end the warm-up at this exact match on training prompts (0: all its steps)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    task = TASKS["addition"]()
    tok = CharTokenizer(task.alphabet)
    tmp = Path(tempfile.mkdtemp())
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        policy, hf_tok = build(task.alphabet, seed)
        supervised_warmup(policy, tok, task, args.warmup_steps, seed=seed, until=args.warmup_until)
        check_cache(policy, [tok.encode(p) for p, _ in task.batch(16, random.Random(seed))])
        held_out = [p for p, _ in task.batch(200, random.Random(10_000 + seed), held_out=True)]
        start_acc = accuracy(policy, tok, task, held_out)
        a_reached, a_acc, a_steps, a_train = run_ascent(copy.deepcopy(policy), seed, args.target, args.updates,
                                                        tmp / f"ascent-s{seed}")
        t_reached, t_acc, t_steps, t_train = run_trl(copy.deepcopy(policy), hf_tok, seed, args.target, args.minutes,
                                                     tmp / f"trl-s{seed}", held_out)
        ratio = (f"{t_reached / a_reached:.1f}×" if a_reached and t_reached else
                 (f"> {args.minutes * 60 / a_reached:.1f}×" if a_reached else "—"))
        row = (f"| {seed} | {start_acc:.1%} | {_seconds(a_reached)} | {a_acc:.1%} ({a_steps} updates, "
               f"{a_train:.0f} s) | "
               f"{_seconds(t_reached)} | {t_acc:.1%} ({t_steps // ITERATIONS} batches, {t_steps} optimizer steps, "
               f"{t_train:.0f} s) | {ratio} |")
        print(row, flush=True)
        rows.append(row)
    import transformers
    import trl

    text = (f"\n## {time.strftime('%Y-%m-%d %H:%M')} — GRPO on addition2 to {args.target:.0%} held-out exact match, "
            f"one GPT-2 (2 x 64) for both; TRL {trl.__version__}, transformers {transformers.__version__}, "
            f"torch {torch.__version__}, one torch thread\n\n`python benchmarks/text_trl.py {' '.join(sys.argv[1:])}`\n\n"
            "| seed | exact match after warm-up | ascent s to target | ascent at stop | TRL s to target | "
            "TRL at stop | TRL / ascent |\n|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n")
    with open(HERE / "results" / "text_trl.md", "a") as f:
        f.write(text)


if __name__ == "__main__":
    main()

"""The loop for text: sample G completions per prompt, score them, estimate, update, record.

It is the control loop with sequences for episodes: ``collect`` is ``model.sample``, the return
is the task's reward, ``estimate`` is the estimator's baseline (``ascent.returns``), ``update`` is
``ascent.algos.sequence.loss`` by autograd. A run directory holds ``config.toml``,
``episodes.csv`` (one row per sampled completion: its prompt, text and reward), ``updates.csv``
(losses, KL to the reference, the policy's per-token entropy, clip fraction, held-out accuracy), ``model.safetensors``,
``curves.png`` and ``checkpoint.safetensors``, from which ``resume_text`` continues the run
exactly (every file as the uninterrupted run writes it, but for the time column).
"""

from __future__ import annotations

import copy
import csv
import json
import math
import random
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from dataclasses import replace as dataclasses_replace
from pathlib import Path
from typing import Any

import tomllib
import torch
from torch import nn

from ascent.algos import sequence
from ascent.checkpoint import (
    flatten_state,
    load_tensors,
    python_rng_meta,
    python_rng_state,
    save_tensors,
    tidy_after_kill,
    unflatten_state,
)
from ascent.errors import AscentError
from ascent.files import atomic_write
from ascent.logging import truncate_csv
from ascent.optim import adam
from ascent.returns import group_normalized_advantages, leave_one_out_advantages
from ascent.rundir import read_seeds_file, write_seeds_file
from ascent.stopping import SignalStop, StopFlag, hand_on, stopped_message
from ascent.text.model import CharTokenizer, TinyCausalLM, Tokenizer, sample_texts, token_log_probs
from ascent.text.tasks import TASKS, Task, accuracy, supervised_warmup

__all__ = ["TextConfig", "train_text", "resume_text", "train_text_seeds", "resume_text_seeds", "load_text_model",
           "ESTIMATORS", "advantages", "is_text_run", "is_text_multi_seed"]

ESTIMATORS = ("reinforce", "reinforce_ma", "reinforce_value", "rloo", "grpo")


@dataclass
class TextConfig:
    """One text run; the estimator fixes the baseline, and the GRPO fields apply to ``grpo``."""

    estimator: str = field(default="grpo", metadata={"doc": "reinforce (no baseline), reinforce_ma (moving "
                                                            "average), reinforce_value (learned V), rloo, grpo"})
    task: str = field(default="addition", metadata={"doc": "addition, addition3 (three-digit numbers) or reverse "
                                                         "(exact-match reward), or addition-partial / "
                                                         "reverse-partial (partial credit)"})
    seed: int = field(default=0, metadata={"doc": "seeds the warm-up, the prompts and the samples"})
    updates: int = field(default=200, metadata={"doc": "the budget: updates (--steps on the command line)"})
    prompts: int = field(default=16, metadata={"doc": "prompts per update"})
    group: int = field(default=8, metadata={"doc": "G, completions sampled per prompt"})
    temperature: float = field(default=1.0, metadata={"doc": "sampling temperature of the completions trained on"})
    lr: float = field(default=3e-4, metadata={"doc": "Adam step size of the RL updates"})
    anneal_lr: bool = field(default=False, metadata={"doc": "decay lr linearly from lr at the first update to "
                                                            "lr/updates at the last, as the control algorithms' "
                                                            "anneal_lr"})
    epochs: int = field(default=1, metadata={"doc": "passes over each batch (GRPO: several, clipped)"})
    clip: float = field(default=0.0, metadata={"doc": "ratio clip epsilon (0: the unclipped REINFORCE form)"})
    kl_coef: float = field(default=0.0, metadata={"doc": "weight of the KL to the frozen reference policy"})
    norm: str = field(default="sum", metadata={"doc": "sum (REINFORCE's sum over tokens), sequence (GRPO's mean "
                                                      "per sequence) or token (mean over all tokens)"})
    scale_advantages: bool = field(default=True, metadata={"doc": "GRPO: divide by the group's std (false: Dr. GRPO)"})
    baseline_decay: float = field(default=0.9, metadata={"doc": "reinforce_ma: the moving average's decay"})
    vf_coef: float = field(default=0.5, metadata={"doc": "reinforce_value: weight of the value loss"})
    warmup_steps: int = field(default=1000, metadata={"doc": "at most this many supervised steps on the task's "
                                                             "answers first"})
    warmup_until: float = field(default=0.2, metadata={"doc": "end the warm-up once the greedy exact match on "
                                                              "training prompts reaches this (0: all warmup_steps), "
                                                              "so RL starts where it succeeds sometimes"})
    eval_every: int = field(default=10, metadata={"doc": "updates between held-out evaluations"})
    eval_prompts: int = field(default=200, metadata={"doc": "held-out prompts per evaluation (greedy exact match)"})
    max_grad_norm: float = field(default=1.0, metadata={"doc": "clip the gradient's global norm to this"})
    d_model: int = field(default=64, metadata={"doc": "the built-in transformer's width"})
    layers: int = field(default=2, metadata={"doc": "the built-in transformer's blocks"})
    model_path: str = field(default="", metadata={"doc": "a local Hugging Face causal LM directory (save_pretrained: "
                                                         "model and tokenizer) to train instead of the built-in "
                                                         "transformer (d_model, layers); needs ascent[text]"})
    checkpoint_every: int = field(default=25, metadata={"doc": "updates between checkpoints (0: only at the end)"})
    torch_threads: int = field(default=0, metadata={"doc": "torch intra-op threads (0: torch's default, every core; "
                                                           "2 is ~20% faster than 1 for this model alone, 1 is right "
                                                           "for runs side by side)"})
    stop_at_accuracy: float = field(default=0.0, metadata={"doc": "stop once the held-out exact match reaches this "
                                                                  "(0: train the whole budget)"})

    def __post_init__(self) -> None:
        problems = [
            (self.estimator in ESTIMATORS, f"estimator={self.estimator!r}: use one of {', '.join(ESTIMATORS)}"),
            (self.task in TASKS, f"task={self.task!r}: use one of {', '.join(TASKS)}"),
            (self.group >= 2 or self.estimator not in ("rloo", "grpo"), f"group={self.group}: RLOO and GRPO "
                                                                        "need at least 2 samples per prompt"),
            (self.norm in ("sum", "sequence", "token"), f"norm={self.norm!r}: use sum, sequence or token"),
            (self.prompts >= 1 and self.group >= 1 and self.updates >= 0 and self.epochs >= 1,
             "prompts, group and epochs must be at least 1, updates at least 0"),
            (self.temperature > 0 and self.lr > 0, "temperature and lr must be positive"),
            (self.checkpoint_every >= 0, f"checkpoint_every={self.checkpoint_every} must be >= 0"),
            (self.torch_threads >= 0, f"torch_threads={self.torch_threads} must be >= 0"),
            (0.0 <= self.warmup_until <= 1.0 and self.warmup_steps >= 0,
             f"warmup_until={self.warmup_until} must be in [0, 1] and warmup_steps={self.warmup_steps} >= 0"),
        ]
        for ok, message in problems:
            if not ok:
                raise AscentError(f"bad text config: {message}")

    @classmethod
    def for_estimator(cls, estimator: str, **overrides: Any) -> TextConfig:
        """The estimator's usual settings: GRPO with 2 clipped epochs, KL 0.04 and per-sequence
        means (as DeepSeekMath); RLOO one unclipped pass with REINFORCE's token sum and the same KL
        penalty to the reference (Ahmadian et al. and TRL's RLOOTrainer penalise the KL too:
        without it the policy's entropy collapsed on the prompts it still failed, and one seed of
        three stalled at 92% on addition); the REINFORCE baselines one unclipped pass, no KL."""
        preset: dict[str, Any] = {"estimator": estimator}
        if estimator == "grpo":
            preset.update(epochs=2, clip=0.2, kl_coef=0.04, norm="sequence")
        elif estimator == "rloo":
            preset.update(kl_coef=0.04)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise AscentError(f"bad text config: unknown field(s) {', '.join(unknown)}")
        return cls(**{**preset, **overrides})


def advantages(rewards: torch.Tensor, cfg: TextConfig, state: dict[str, float], values: torch.Tensor | None
               ) -> torch.Tensor:
    """``[P, G]`` rewards to ``[P * G]`` advantages by the estimator's baseline; ``state`` carries
    the moving average between updates (updated after use: the baseline never sees the sample)."""
    if cfg.estimator == "reinforce":
        adv = rewards
    elif cfg.estimator == "reinforce_ma":
        adv = rewards - state.get("baseline", 0.0)
        state["baseline"] = cfg.baseline_decay * state.get("baseline", 0.0) + (1 - cfg.baseline_decay) * float(rewards.mean())
    elif cfg.estimator == "reinforce_value":
        assert values is not None
        adv = rewards - values.reshape(rewards.shape).detach()
    elif cfg.estimator == "rloo":
        adv = leave_one_out_advantages(rewards)
    else:
        adv = group_normalized_advantages(rewards, scale=cfg.scale_advantages)
    return adv.reshape(-1)


def _values(model: Any, tokens: torch.Tensor, prompt_len: int) -> torch.Tensor:
    """V(x) ``[B]`` from the last prompt position (which sees the prompt only)."""
    return model.value_head(model.hidden(tokens[:, :prompt_len])[:, -1]).squeeze(-1)


def train_text(cfg: TextConfig, out: str | Path, *, task: Task | None = None, init: nn.Module | None = None,
               progress: bool = False, force: bool = False) -> dict[str, Any]:
    """Train by ``cfg``; ``task`` replaces the named one (a user reward), ``init`` starts from that
    model instead of a fresh warm-up (the same warm-up checkpoint for every estimator compared);
    ``force`` replaces a run directory that holds an earlier run (ascent's files only).
    Returns {"run_dir", "accuracy_before", "accuracy", "seconds", "updates", "samples"}."""
    from ascent.rundir import prepare, remove_failed_start

    out = Path(out)
    lock, created = prepare(out, force=force)
    started: list[bool] = []
    try:
        task = task or TASKS[cfg.task]()
        atomic_write(out / "config.toml", _to_toml(cfg, task).encode())
        _use_threads(cfg)  # before the warm-up, which is part of the run
        run = _TextRun.start(cfg, task, init)
        return run.train(out, progress, started)
    except SignalStop as stop:
        stopped = stop
    except BaseException:
        if not started:  # failed or stopped before its first update (in the warm-up): no run directory left
            remove_failed_start(out, created)
        raise
    finally:
        lock.release()
    return hand_on(stopped)  # once the run is saved and unlocked: a Ctrl-C's KeyboardInterrupt


def resume_text(run_dir: str | Path, *, updates: int | None = None, task: Task | None = None,
                progress: bool = False) -> dict[str, Any]:
    """Continue a text run from its checkpoint, to its own budget or to ``updates`` (a new budget:
    config.toml records it). A finished run is left as it is. ``task`` gives a run of your own
    reward its task again (a function cannot be recorded)."""
    from ascent.rundir import RunLock

    run_dir = Path(run_dir)
    cfg, task_name = _read_config(run_dir)
    task = task or _builtin_task(cfg, task_name, run_dir)
    if task.name != task_name:
        raise AscentError(f"{run_dir} was trained on the task {task_name!r}, not {task.name!r}")
    with RunLock(run_dir):
        tensors, meta = load_tensors(run_dir / "checkpoint", "text-checkpoint")
        tidy_after_kill(run_dir, "text-checkpoint")
        if updates is not None:
            if updates < int(meta["update"]):
                raise AscentError(f"{run_dir} is at update {meta['update']}; a new budget of {updates} updates "
                                  "is behind it")
            cfg = TextConfig(**{**asdict(cfg), "updates": updates})
        if meta.get("finished") and (updates is None or int(meta["update"]) >= cfg.updates):
            print(f"{run_dir} is finished ({cfg.updates} updates); nothing changed; extend it with --steps N",
                  file=sys.stderr)
            return _result(run_dir, meta, cfg)
        atomic_write(run_dir / "config.toml", _to_toml(cfg, task).encode())
        _use_threads(cfg)
        run = _TextRun.restore(cfg, task, tensors, meta, run_dir)
        print(f"resumed {run_dir} at update {run.update}", file=sys.stderr)
        try:
            return run.train(run_dir, progress, [True])
        except SignalStop as stop:
            stopped = stop
    return hand_on(stopped)  # outside the lock: a Ctrl-C's KeyboardInterrupt, once the run is saved


def train_text_seeds(cfg: TextConfig, seeds: list[int], out: str | Path, *, task: Task | None = None,
                     progress: bool = False, force: bool = False) -> list[dict[str, Any]]:
    """``cfg`` once per seed, one after another (a text run already uses every core), each an
    ordinary run in ``out/seed_k``, with ``out/seeds.json`` as a multi-seed control run has it:
    ``ascent report OUT`` and ``ascent plot OUT`` take the whole, ``resume_text_seeds`` continues it."""
    from ascent.multiseed import prepare_seeds_directory

    out = Path(out)
    if len(seeds) < 1 or len(set(seeds)) != len(seeds):
        raise AscentError(f"seeds must be distinct and at least one, got {seeds}")
    prepare_seeds_directory(out, force)
    write_seeds_file(out, {"algo": cfg.estimator, "env_id": f"text:{cfg.task}", "seeds": list(seeds),
                           "config": asdict(cfg)})
    return _each_seed(out, cfg, list(seeds), None, task, progress)


def resume_text_seeds(out: str | Path, *, updates: int | None = None, task: Task | None = None,
                      progress: bool = False) -> list[dict[str, Any]]:
    """Continue ``train_text_seeds``'s run: each seed from its checkpoint, and a seed that had
    none yet (the run stopped before it got that far) from the start."""
    out = Path(out)
    saved = read_seeds_file(out)
    if saved is None or "config" not in saved:
        raise AscentError(f"cannot resume {out}: no seeds.json of a multi-seed text run there")
    return _each_seed(out, TextConfig(**saved["config"]), list(saved["seeds"]), updates, task, progress)


def _each_seed(out: Path, cfg: TextConfig, seeds: list[int], updates: int | None, task: Task | None,
               progress: bool) -> list[dict[str, Any]]:
    results = []
    for s in seeds:
        d = out / f"seed_{s}"
        if (d / "checkpoint.safetensors").exists():
            results.append(resume_text(d, updates=updates, task=task, progress=progress))
        else:  # force: what a seed stopped before its first checkpoint left is its own files
            seeded = dataclasses_replace(cfg, seed=s, updates=updates or cfg.updates)
            results.append(train_text(seeded, d, task=task, progress=progress, force=True))
    return results


def is_text_multi_seed(out: str | Path) -> bool:
    """Whether ``out`` holds ``train_text_seeds``'s runs (its seeds.json names a text task)."""
    saved = read_seeds_file(out)
    return saved is not None and str(saved.get("env_id", "")).startswith("text:")


def is_text_run(run_dir: str | Path) -> bool:
    """Whether ``run_dir`` holds a text run (its config.toml names a sequence estimator)."""
    path = Path(run_dir) / "config.toml"
    try:
        return path.exists() and "estimator" in tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError):
        return False


def load_text_model(run_dir: str | Path) -> tuple[nn.Module, Tokenizer, TextConfig, str]:
    """(the trained model, its tokenizer, the run's config, its task's name) from a text run."""
    run_dir = Path(run_dir)
    cfg, task_name = _read_config(run_dir)
    tensors, meta = load_tensors(run_dir / "model", "text-model")
    model, tok = _new_model(cfg, str(meta["alphabet"]))
    try:
        model.load_state_dict(tensors)
    except RuntimeError as e:
        raise AscentError(f"{run_dir}/model.safetensors does not fit its config ({str(e).splitlines()[0]})") from None
    return model.eval(), tok, cfg, task_name


def describe_text(estimator: str) -> str:
    """Every text config field with the estimator's default and its meaning, for ``ascent config``."""
    cfg = TextConfig.for_estimator(estimator)
    rows = [f"  {f.name:<22} {json.dumps(getattr(cfg, f.name)):<14} {f.metadata.get('doc', '')}" for f in fields(cfg)]
    return (f"{estimator} text config fields (name, default, meaning; ascent train {estimator} text:TASK "
            "--set KEY=VALUE):\n" + "\n".join(rows))


def _to_toml(cfg: TextConfig, task: Task) -> str:
    return f"task_name = {json.dumps(task.name)}\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in asdict(cfg).items())


def _read_config(run_dir: Path) -> tuple[TextConfig, str]:
    try:
        values = tomllib.loads((run_dir / "config.toml").read_text())
    except FileNotFoundError:
        raise AscentError(f"no text run at {run_dir} (no config.toml)") from None
    except tomllib.TOMLDecodeError as e:
        raise AscentError(f"{run_dir}/config.toml is not valid TOML ({e})") from None
    task_name = str(values.pop("task_name", ""))
    known = {f.name for f in fields(TextConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise AscentError(f"{run_dir}/config.toml has unknown text config field(s) {', '.join(unknown)}")
    try:
        return TextConfig(**values), task_name
    except TypeError as e:
        raise AscentError(f"{run_dir}/config.toml: {e}") from None


def _builtin_task(cfg: TextConfig, task_name: str, run_dir: Path) -> Task:
    task = TASKS[cfg.task]()
    if task.name != task_name:
        raise AscentError(f"{run_dir} was trained on a task of your own ({task_name!r}); resume it from Python "
                          "with resume_text(run_dir, task=...)")
    return task


def _use_threads(cfg: TextConfig) -> None:
    if cfg.torch_threads:  # 0 leaves torch's own choice (or the caller's) alone
        torch.set_num_threads(cfg.torch_threads)


def _new_model(cfg: TextConfig, alphabet: str) -> tuple[nn.Module, Tokenizer]:
    """A fresh policy and its tokenizer: the built-in transformer over the task's characters, or
    the local Hugging Face model ``cfg.model_path`` names, as saved there."""
    if cfg.model_path:
        from ascent.text.hf import load_pretrained

        return load_pretrained(cfg.model_path)
    tok = CharTokenizer(alphabet)
    return TinyCausalLM(tok.vocab_size, max_len=24, d_model=cfg.d_model, layers=cfg.layers), tok


def _result(run_dir: Path, meta: dict[str, Any], cfg: TextConfig) -> dict[str, Any]:
    return {"run_dir": run_dir, "accuracy_before": float(meta["accuracy_before"]), "accuracy": float(meta["accuracy"]),
            "seconds": float(meta["seconds"]), "updates": int(meta["update"]),
            "samples": int(meta["update"]) * cfg.prompts * cfg.group}


def _lr_at(cfg: TextConfig, update: int) -> float:
    """The learning rate of update ``update`` (1-based): ``lr``, or with ``anneal_lr`` the linear
    decay ``lr * (1 - (update - 1) / updates)``."""
    return cfg.lr * (1.0 - (update - 1) / cfg.updates) if cfg.anneal_lr else cfg.lr


@dataclass
class _TextRun:
    """Everything a text run carries from one update to the next, and so everything it checkpoints."""

    cfg: TextConfig
    task: Task
    tok: Tokenizer
    model: nn.Module
    reference: nn.Module
    opt: torch.optim.Optimizer
    rng: random.Random  # the training prompts
    gen: torch.Generator  # the sampled completions
    baseline: dict[str, float]
    before: float
    accuracy: float
    update: int = 0
    seconds: float = 0.0

    @classmethod
    def start(cls, cfg: TextConfig, task: Task, init: nn.Module | None) -> _TextRun:
        torch.manual_seed(cfg.seed)
        tok: Tokenizer
        if init is not None:  # a model of the task's character ids (benchmarks/text_trl.py builds one)
            model, tok = copy.deepcopy(init), CharTokenizer(task.alphabet)
        else:
            model, tok = _new_model(cfg, task.alphabet)
            supervised_warmup(model, tok, task, cfg.warmup_steps, seed=cfg.seed, until=cfg.warmup_until)
        reference = copy.deepcopy(model).requires_grad_(False)  # pi_ref: the policy RL starts from
        opt = adam(model.parameters(), lr=cfg.lr)
        run = cls(cfg, task, tok, model, reference, opt, random.Random(cfg.seed),
                  torch.Generator().manual_seed(cfg.seed), {}, 0.0, 0.0)
        run.before = run.accuracy = accuracy(model, tok, task, run.held_out())
        return run

    @classmethod
    def restore(cls, cfg: TextConfig, task: Task, tensors: dict[str, torch.Tensor], meta: dict[str, Any],
                run_dir: Path) -> _TextRun:
        model, tok = _new_model(cfg, task.alphabet)
        reference = copy.deepcopy(model).requires_grad_(False)  # its weights come from the checkpoint below
        opt = adam(model.parameters(), lr=cfg.lr)
        gen = torch.Generator()
        rng = random.Random()
        try:
            model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
            reference.load_state_dict({k[10:]: v for k, v in tensors.items() if k.startswith("reference.")})
            opt.load_state_dict(unflatten_state(meta["optimizer"], tensors))
            gen.set_state(tensors["rng.sampling"])
            torch.set_rng_state(tensors["rng.torch"])
            rng.setstate(python_rng_state(meta["rng.prompts"]))
            update, rows = int(meta["update"]), int(meta["rows"])
            run = cls(cfg, task, tok, model, reference, opt, rng, gen, {k: float(v) for k, v in meta["baseline"].items()},
                      float(meta["accuracy_before"]), float(meta["accuracy"]), update, float(meta["seconds"]))
        except (KeyError, ValueError, TypeError, RuntimeError) as e:
            raise AscentError(f"checkpoint in {run_dir} is damaged or does not fit its config "
                              f"({str(e).splitlines()[0] if str(e) else type(e).__name__}); restore it, or start afresh"
                              ) from None
        if rows != update * cfg.prompts * cfg.group:
            raise AscentError(f"checkpoint in {run_dir} is damaged (rows {rows} for update {update})")
        truncate_csv(run_dir / "episodes.csv", rows)
        truncate_csv(run_dir / "updates.csv", update)
        return run

    def held_out(self) -> list[str]:
        return [p for p, _ in self.task.batch(self.cfg.eval_prompts, random.Random(10_000 + self.cfg.seed), held_out=True)]

    def train(self, out: Path, progress: bool, started: list[bool]) -> dict[str, Any]:
        cfg, model, tok, task = self.cfg, self.model, self.tok, self.task
        held_out = self.held_out()
        resuming = self.update > 0
        start = time.perf_counter() - self.seconds
        up_writer: csv.DictWriter | None = None
        stopped_by: int | None = None
        mode = "a" if resuming else "w"
        with open(out / "episodes.csv", mode, newline="") as ep_file, \
                open(out / "updates.csv", mode, newline="") as up_file, StopFlag() as stop:
            episodes = csv.writer(ep_file)
            if not resuming:
                episodes.writerow(["update", "prompt", "completion", "reward"])
            started.append(True)
            while self.update < cfg.updates:
                self.update += 1
                update = self.update
                pairs = task.batch(cfg.prompts, self.rng)
                prompts = [p for p, _ in pairs]
                model.eval()
                s, texts = sample_texts(model, tok, prompts, cfg.group, task.max_new, cfg.temperature, self.gen)
                rewards = torch.tensor([task.reward(prompts[i // cfg.group], t) for i, t in enumerate(texts)])
                for i, (t, r) in enumerate(zip(texts, rewards.tolist())):
                    episodes.writerow([update, prompts[i // cfg.group], t, r])
                with torch.no_grad():
                    ref_lp = token_log_probs(self.reference, s.tokens, s.prompt_len, tok.EOS)
                    values = _values(model, s.tokens, s.prompt_len) if cfg.estimator == "reinforce_value" else None
                adv = advantages(rewards.reshape(cfg.prompts, cfg.group), cfg, self.baseline, values)
                batch = sequence.SequenceBatch(s.mask, s.log_probs, ref_lp, adv)
                model.train()
                lr = _lr_at(cfg, update)
                for group in self.opt.param_groups:  # set every update: a resumed run's lr is its update's
                    group["lr"] = lr
                for _ in range(cfg.epochs):
                    lp = token_log_probs(model, s.tokens, s.prompt_len, tok.EOS)
                    loss, metrics = sequence.loss(lp, batch, cfg.clip, cfg.kl_coef, cfg.norm)
                    if cfg.estimator == "reinforce_value":
                        value_loss = (_values(model, s.tokens, s.prompt_len) - rewards).square().mean()
                        loss = loss + cfg.vf_coef * value_loss
                        metrics["loss/value"] = value_loss.detach()
                    self.opt.zero_grad()
                    loss.backward()
                    grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm or math.inf))
                    self.opt.step()
                if update % cfg.eval_every == 0 or update == cfg.updates:
                    self.accuracy = accuracy(model, tok, task, held_out)
                    if cfg.stop_at_accuracy and self.accuracy >= cfg.stop_at_accuracy:
                        cfg = self.cfg = TextConfig(**{**asdict(cfg), "updates": update})  # done: the budget ends here
                self.seconds = time.perf_counter() - start
                row = {"update": update, "samples": update * cfg.prompts * cfg.group, "time": round(self.seconds, 3),
                       "reward/mean": float(rewards.mean()), **{k: float(v) for k, v in metrics.items()},
                       "policy/entropy": float(sequence.reduce_tokens(s.entropy, s.mask, "token")),
                       "grad/norm": grad_norm, "train/lr": lr, "eval/accuracy": self.accuracy}
                if up_writer is None:
                    up_writer = csv.DictWriter(up_file, fieldnames=list(row))
                    if not resuming:
                        up_writer.writeheader()
                up_writer.writerow(row)
                if progress:
                    print(f"update {update}: reward {float(rewards.mean()):.3f}, held-out accuracy "
                          f"{self.accuracy:.3f}", flush=True)
                stopping = stop.signal is not None and update < cfg.updates  # (at the last update: finish)
                if stopping or (cfg.checkpoint_every and update % cfg.checkpoint_every == 0 and update < cfg.updates):
                    ep_file.flush()
                    up_file.flush()
                    self.checkpoint(out, finished=False)
                if stopping:
                    stopped_by = stop.signal
                    break
        if stopped_by is not None:
            print(stopped_message(stopped_by, out), file=sys.stderr)
            raise SignalStop(stopped_by, self.summary(out))
        # the files first, the checkpoint that says "finished" last: a kill before it resumes and
        # writes them all again
        save_tensors(out / "model", model.state_dict(), {"alphabet": task.alphabet, "task": task.name,
                                                         "config": asdict(cfg)}, "text-model")
        _draw_curves(out)
        self.checkpoint(out, finished=True)
        return self.summary(out)

    def summary(self, out: Path) -> dict[str, Any]:
        """What ``train_text`` returns."""
        return {"run_dir": out, "accuracy_before": self.before, "accuracy": self.accuracy, "seconds": self.seconds,
                "updates": self.update, "samples": self.update * self.cfg.prompts * self.cfg.group}

    def checkpoint(self, out: Path, finished: bool) -> None:
        tensors: dict[str, torch.Tensor] = {f"model.{k}": v for k, v in self.model.state_dict().items()}
        tensors.update({f"reference.{k}": v for k, v in self.reference.state_dict().items()})
        optimizer = flatten_state("opt", self.opt.state_dict(), tensors)
        tensors["rng.sampling"] = self.gen.get_state()
        tensors["rng.torch"] = torch.get_rng_state()
        meta = {"update": self.update, "rows": self.update * self.cfg.prompts * self.cfg.group, "finished": finished,
                "accuracy_before": self.before, "accuracy": self.accuracy, "seconds": self.seconds,
                "baseline": self.baseline, "optimizer": optimizer, "rng.prompts": python_rng_meta(self.rng.getstate()),
                "task": self.task.name}
        save_tensors(out / "checkpoint", tensors, meta, "text-checkpoint")


def _draw_curves(out: Path) -> None:
    from ascent.plots import save_text_curves

    try:
        save_text_curves([out], out / "curves.png")
    except Exception as e:  # noqa: BLE001 - a plot must never cost the run
        print(f"warning: could not draw curves.png: {e}", file=sys.stderr)

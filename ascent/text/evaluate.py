"""``ascent eval`` for a text run: held-out exact match of the trained model against the policy it
started from, with a few held-out prompts answered by each."""

from __future__ import annotations

import copy
import random
from pathlib import Path
from typing import Any

from ascent.checkpoint import load_tensors
from ascent.errors import AscentError
from ascent.text.model import sample_texts
from ascent.text.tasks import TASKS, accuracy
from ascent.text.train import load_text_model

__all__ = ["evaluate_text"]


def evaluate_text(run_dir: str | Path, prompts: int = 200, show: int = 5, greedy: bool = True,
                  seed: int = 0) -> dict[str, Any]:
    """{"task", "prompts", "accuracy", "accuracy_before", "samples": [(prompt, before, after)]} on
    ``prompts`` held-out prompts (greedy completions, or sampled ones with ``greedy=False``)."""
    run_dir = Path(run_dir)
    model, tok, cfg, task_name = load_text_model(run_dir)
    task = TASKS[cfg.task]()
    if task.name != task_name:
        raise AscentError(f"{run_dir} was trained on a task of your own ({task_name!r}); evaluate it from Python "
                          "with ascent.text.accuracy(model, tokenizer, task, prompts)")
    if prompts < 1:
        raise AscentError(f"--episodes {prompts} must be at least 1 (held-out prompts)")
    tensors, _ = load_tensors(run_dir / "checkpoint", "text-checkpoint")
    reference = copy.deepcopy(model)  # the same architecture, given the starting weights
    reference.load_state_dict({k[10:]: v for k, v in tensors.items() if k.startswith("reference.")})
    held_out = [p for p, _ in task.batch(prompts, random.Random(20_000 + seed), held_out=True)]
    shown = held_out[:show]

    def answers(m: Any) -> list[str]:
        return sample_texts(m, tok, shown, 1, task.max_new, temperature=1e-4)[1]

    return {"task": task_name, "prompts": prompts,
            "accuracy": accuracy(model, tok, task, held_out, greedy=greedy, seed=seed),
            "accuracy_before": accuracy(reference, tok, task, held_out, greedy=greedy, seed=seed),
            "samples": list(zip(shown, answers(reference), answers(model)))}

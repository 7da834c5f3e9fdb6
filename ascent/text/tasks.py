"""Verifiable prompt -> answer tasks with exact rewards, cheap enough for a CPU.

A task draws prompts with their answers, scores a completion exactly, and keeps a held-out split:
prompts it never trains on, for the exact-match accuracy that says whether a policy learned the
rule or the training prompts. ``supervised_warmup`` fits a model to the task's own answers for a
few steps, so that RL starts from a policy that succeeds sometimes but not often.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from ascent.optim import adam
from ascent.text.model import Tokenizer, sample_texts

__all__ = ["Task", "addition", "reverse", "custom", "partial_credit", "TASKS", "supervised_warmup", "accuracy"]


@dataclass
class Task:
    """``draw(rng, held_out) -> (prompt, answer)``; ``reward(prompt, completion) -> float``;
    ``answer(prompt)``, where given, is the one right completion, and exact-match accuracy counts
    completions equal to it (without it, accuracy is the mean reward)."""

    name: str
    alphabet: str
    max_new: int  # completion tokens, EOS included
    draw: Callable[[random.Random, bool], tuple[str, str]]
    reward: Callable[[str, str], float]
    answer: Callable[[str], str] | None = None

    def correct(self, prompt: str, completion: str) -> float:
        """1.0 for the exact answer (or the reward, for a task without one)."""
        return float(completion == self.answer(prompt)) if self.answer is not None else self.reward(prompt, completion)

    def batch(self, n: int, rng: random.Random, held_out: bool = False) -> list[tuple[str, str]]:
        return [self.draw(rng, held_out) for _ in range(n)]


def _exact(expected: Callable[[str], str]) -> Callable[[str, str], float]:
    return lambda prompt, completion: float(completion == expected(prompt))


def partial_credit(task: Task) -> Task:
    """``task`` scored by the fraction of answer characters in their place (``098`` for ``099``:
    2/3), over the longer of answer and completion, so a wrong length costs too; exact match, the
    accuracy, is unchanged. Every completion that is nearly right now earns most of the reward,
    the common offset a baseline exists to remove (the text tutorial measures what it does)."""
    expected = task.answer
    if expected is None:
        raise ValueError(f"task {task.name!r} has no answer to give partial credit against")

    def reward(prompt: str, completion: str) -> float:
        want = expected(prompt)
        return sum(a == b for a, b in zip(want, completion)) / max(len(want), len(completion), 1)

    return Task(f"{task.name}-partial", task.alphabet, task.max_new, task.draw, reward, expected)


def addition(digits: int = 2) -> Task:
    """``a+b=`` with a, b of up to ``digits`` digits; reward 1 for the exact sum, written with
    ``digits + 1`` digits as an odometer shows it (``7+91=098``). Held out: the pairs with
    (a + 3b) % 7 == 0, about one in seven.

    The fixed width is what makes the task learnable by a small model: with the natural width, the
    first digit of the answer is "1" for every sum of 100 or more and anything else otherwise, and
    a 2-layer model fitted to the answers settles at ~50% by writing "1" first every time
    (measured: 49% held-out after 2,400 supervised steps, against 96% after 900 at fixed width)."""
    top = 10**digits

    def sum_of(a: int, b: int) -> str:
        return f"{a + b:0{digits + 1}d}"

    def draw(rng: random.Random, held_out: bool) -> tuple[str, str]:
        while True:
            a, b = rng.randrange(top), rng.randrange(top)
            if ((a + 3 * b) % 7 == 0) == held_out:
                return f"{a}+{b}=", sum_of(a, b)

    def answer(prompt: str) -> str:
        a, b = prompt.rstrip("=").split("+")
        return sum_of(int(a), int(b))

    return Task(f"addition{digits}", "0123456789+=", digits + 2, draw, _exact(answer), answer)


def reverse(length: int = 4, letters: str = "abcde") -> Task:
    """``abcd>`` -> ``dcba`` over ``letters``; held out: the strings whose first letter is the last of
    ``letters``."""

    def draw(rng: random.Random, held_out: bool) -> tuple[str, str]:
        while True:
            s = "".join(rng.choice(letters) for _ in range(length))
            if (s[0] == letters[-1]) == held_out:
                return s + ">", s[::-1]

    def answer(prompt: str) -> str:
        return prompt.rstrip(">")[::-1]

    return Task(f"reverse{length}", letters + ">", length + 1, draw, _exact(answer), answer)


def custom(name: str, alphabet: str, max_new: int, draw: Callable[[random.Random, bool], tuple[str, str]],
           reward: Callable[[str, str], float]) -> Task:
    """A task of your own: ``draw(rng, held_out)`` gives a prompt (and a reference answer for the
    warm-up), ``reward(prompt, completion)`` scores a completion (any float)."""
    return Task(name, alphabet, max_new, draw, reward)


TASKS: dict[str, Callable[[], Task]] = {
    "addition": addition,
    "addition3": lambda: addition(3),
    "reverse": reverse,
    "addition-partial": lambda: partial_credit(addition()),
    "reverse-partial": lambda: partial_credit(reverse()),
}


def supervised_warmup(model: nn.Module, tok: Tokenizer, task: Task, steps: int, *, batch: int = 64,
                      lr: float = 3e-3, seed: int = 0, until: float = 0.0, check_every: int = 25) -> int:
    """Cross-entropy on the task's own prompt + answer + EOS, answer tokens only, for at most
    ``steps`` steps; with ``until`` > 0, stop once the greedy exact match on 200 training prompts
    reaches it (checked every ``check_every`` steps). Returns the steps taken.

    A fixed number of steps lands different seeds far apart (addition, 450 steps: 9.5% for one
    seed, 83% for another); stopping at an accuracy starts every seed's RL from the same place."""
    rng = random.Random(seed)
    probe = [p for p, _ in task.batch(200, random.Random(30_000 + seed))] if until > 0 else []
    opt = adam(model.parameters(), lr=lr)
    for step in range(steps):
        if probe and step % check_every == 0 and step > 0 and accuracy(model, tok, task, probe) >= until:
            return step
        pairs = task.batch(batch, rng)
        rows = [tok.encode(p) + tok.encode(a) + [tok.EOS] for p, a in pairs]
        width = max(len(r) for r in rows)
        tokens = torch.tensor([[tok.PAD] * (width - len(r)) + r for r in rows])
        targets = tokens[:, 1:].clone()
        for i, (_, a) in enumerate(pairs):  # only the answer (and its EOS) is scored
            targets[i, : width - 1 - (len(a) + 1)] = -100
        logits = model(tokens[:, :-1])
        loss = torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), targets.reshape(-1))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return steps


@torch.no_grad()
def accuracy(model: nn.Module, tok: Tokenizer, task: Task, prompts: list[str], greedy: bool = True,
             seed: int = 0) -> float:
    """Exact-match accuracy (``Task.correct``) of one completion per prompt: the greedy one
    (temperature -> 0), or a sample."""
    gen = torch.Generator().manual_seed(seed)
    _, texts = sample_texts(model, tok, prompts, 1, task.max_new, 1e-4 if greedy else 1.0, gen)
    return sum(task.correct(p, c) for p, c in zip(prompts, texts)) / len(prompts)

"""A small causal transformer over characters, and sampling G completions per prompt from it.

Token selection as a policy: the state is the prompt with the tokens so far, the action the next
token, pi_theta(y_t | x, y_<t) the softmax of the model's logits; a completion's log-probability
is the sum of its tokens'. Everything is built here, nothing downloaded.

Shapes: ``[B, L]`` token ids (B sequences, L positions), ``[B, L, V]`` logits over V tokens.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import nn

__all__ = ["Tokenizer", "CharTokenizer", "TinyCausalLM", "Samples", "sample", "sample_texts", "token_log_probs"]


class Tokenizer(Protocol):
    """What the text loop asks of a tokenizer (``CharTokenizer``, ``ascent.text.hf.HFTokenizer``)."""

    PAD: int
    EOS: int

    @property
    def vocab_size(self) -> int: ...

    def encode(self, text: str) -> list[int]: ...

    def decode(self, ids: list[int]) -> str: ...


class CharTokenizer:
    """One token per character of ``alphabet``, plus padding (0) and end of sequence (1)."""

    PAD, EOS = 0, 1

    def __init__(self, alphabet: str) -> None:
        if len(set(alphabet)) != len(alphabet):
            raise ValueError(f"alphabet {alphabet!r} repeats a character")
        self.alphabet = alphabet
        self._ids = {c: i + 2 for i, c in enumerate(alphabet)}

    @property
    def vocab_size(self) -> int:
        return len(self.alphabet) + 2

    def encode(self, text: str) -> list[int]:
        try:
            return [self._ids[c] for c in text]
        except KeyError as e:
            raise ValueError(f"character {e.args[0]!r} is not in the alphabet {self.alphabet!r}") from None

    def decode(self, ids: list[int]) -> str:
        """The characters up to the first end of sequence (padding skipped)."""
        out = []
        for i in ids:
            if i == self.EOS:
                break
            if i >= 2:
                out.append(self.alphabet[i - 2])
        return "".join(out)


class TinyCausalLM(nn.Module):
    """Token and position embeddings, pre-norm transformer blocks with a causal mask, and a linear
    read-out to the vocabulary; a scalar value head on the last layer for the learned baseline."""

    def __init__(self, vocab_size: int, max_len: int = 32, d_model: int = 64, layers: int = 2, heads: int = 4) -> None:
        super().__init__()
        self.vocab_size, self.max_len = vocab_size, max_len
        self.embed = nn.Embedding(vocab_size, d_model)
        self.position = nn.Embedding(max_len, d_model)
        block = nn.TransformerEncoderLayer(d_model, heads, 4 * d_model, dropout=0.0, batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(block, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d_model)
        self.out = nn.Linear(d_model, vocab_size)
        self.value_head = nn.Linear(d_model, 1)
        pad = torch.zeros(vocab_size, dtype=torch.bool)
        pad[CharTokenizer.PAD] = True
        self.register_buffer("pad_token", pad, persistent=False)  # made once, moves with the model
        nn.init.normal_(self.embed.weight, std=0.02)
        nn.init.normal_(self.position.weight, std=0.02)

    def hidden(self, tokens: torch.Tensor) -> torch.Tensor:
        """``[B, L, d_model]``: position t sees tokens 0..t only."""
        length = tokens.shape[1]
        if length > self.max_len:
            raise ValueError(f"a sequence of {length} tokens for a model of {self.max_len} positions")
        x = self.embed(tokens) + self.position(torch.arange(length, device=tokens.device))
        mask = torch.triu(torch.full((length, length), -math.inf, device=tokens.device), diagonal=1)
        return self.norm(self.blocks(x, mask=mask, is_causal=True))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, L, V]`` of the token after each position. Padding is layout, never a token
        to say: its logit is pinned far below the rest, so the policy's distribution is the one
        the sampler draws from, and no gradient can move probability into it."""
        return self.out(self.hidden(tokens)).masked_fill(self.pad_token, -1e9)


@dataclass
class Samples:
    """G completions for each of P prompts, flattened prompt-major to B = P * G rows."""

    tokens: torch.Tensor  # [B, Lp + Lc]: prompt (left-padded to Lp) then completion (padded after EOS)
    prompt_len: int  # Lp
    mask: torch.Tensor  # [B, Lc] bool: the completion's tokens up to and including its EOS
    log_probs: torch.Tensor  # [B, Lc] log pi of each completion token at sampling time (0 where masked)
    group: int  # G
    entropy: torch.Tensor  # [B, Lc] H(pi(. | x, y_<t)) at temperature 1 where each token was drawn (0 where masked)


def _left_pad(prompts: list[list[int]], pad: int) -> torch.Tensor:
    width = max(len(p) for p in prompts)
    return torch.tensor([[pad] * (width - len(p)) + p for p in prompts], dtype=torch.long)


@torch.no_grad()
def sample(model: nn.Module, prompts: list[list[int]], group: int, max_new: int, temperature: float = 1.0,
           generator: torch.Generator | None = None, pad: int = CharTokenizer.PAD,
           eos: int = CharTokenizer.EOS) -> Samples:
    """``group`` completions of up to ``max_new`` tokens for each prompt, drawn token by token from
    softmax(logits / temperature); a completion ends at its first EOS. Prompts are left-padded so
    that every completion starts at the same position. The log-probs kept are the model's own at
    temperature 1, the ones the losses compare against.

    A model may offer ``next_token_logits(tokens, cache) -> (logits [B, V], cache)``, called with
    the whole sequence so far and what it returned the step before (None at the first): a KV
    cache there saves recomputing the prefix for every new token. Its logits must be those of
    ``model(tokens)[:, -1]``; without it, that is what runs. ``pad`` and ``eos`` are the
    tokenizer's ids (the same id for both, as GPT-2's, works too)."""
    if temperature <= 0:
        raise ValueError(f"temperature={temperature} must be positive")
    base = _left_pad(prompts, pad).repeat_interleave(group, 0)
    tokens = base
    done = torch.zeros(base.shape[0], dtype=torch.bool)
    chosen = []  # log pi(y_t | x, y_<t) at temperature 1, from the logits each draw used
    entropies = []  # the exact entropy of that distribution: the logits are at hand, so no estimate is needed
    incremental = getattr(model, "next_token_logits", None)
    cache = None
    for _ in range(max_new):
        if incremental is not None:
            logits, cache = incremental(tokens, cache)
            logits = logits.float()
        else:
            logits = model(tokens)[:, -1].float()
        nxt = torch.multinomial(torch.softmax(logits / temperature, -1), 1, generator=generator).squeeze(1)
        nxt = torch.where(done, torch.full_like(nxt, pad), nxt)
        # causal attention: these are the logits a teacher-forced pass gives at this position, so
        # no second forward pass is needed for the log-probs the losses compare against
        log_pi = torch.log_softmax(logits, -1)
        chosen.append(log_pi.gather(-1, nxt[:, None]).squeeze(1))
        entropies.append(torch.special.entr(log_pi.exp()).sum(-1))
        tokens = torch.cat([tokens, nxt[:, None]], 1)
        done |= nxt == eos
        if bool(done.all()):
            break
    completion = tokens[:, base.shape[1]:]
    mask = _up_to_first(completion, eos)
    log_probs = torch.where(mask, torch.stack(chosen, 1), 0.0)
    entropy = torch.where(mask, torch.stack(entropies, 1), 0.0)
    return Samples(tokens, base.shape[1], mask, log_probs, group, entropy)


def sample_texts(model: nn.Module, tok: Tokenizer, prompts: list[str], group: int, max_new: int,
                 temperature: float = 1.0, generator: torch.Generator | None = None) -> tuple[Samples, list[str]]:
    """``sample`` on text: the prompts encoded by ``tok``, the completions drawn with its padding
    and EOS ids, and decoded (prompt-major, ``group`` per prompt)."""
    s = sample(model, [tok.encode(p) for p in prompts], group, max_new, temperature, generator, pad=tok.PAD,
               eos=tok.EOS)
    return s, [tok.decode(row) for row in s.tokens[:, s.prompt_len:].tolist()]


def _up_to_first(completion: torch.Tensor, eos: int) -> torch.Tensor:
    """``[B, Lc]`` bool: the tokens up to and including each row's first EOS. Everything after it
    is padding the sampler filled in (the padding id is never drawn: its logit is pinned, or it
    is EOS itself), so this is the mask whether or not the tokenizer pads with EOS."""
    is_eos = (completion == eos).long()
    return (torch.cumsum(is_eos, 1) - is_eos) == 0


def token_log_probs(model: nn.Module, tokens: torch.Tensor, prompt_len: int, eos: int = CharTokenizer.EOS
                    ) -> torch.Tensor:
    """log pi(y_t | x, y_<t) ``[B, Lc]`` of each completion token (teacher-forced, differentiable);
    0 after a completion's EOS, where the sampler only padded."""
    logits = model(tokens[:, :-1])[:, prompt_len - 1:]
    targets = tokens[:, prompt_len:]
    log_probs = torch.log_softmax(logits.float(), -1).gather(-1, targets[..., None]).squeeze(-1)
    return log_probs.masked_fill(~_up_to_first(targets, eos), 0.0)

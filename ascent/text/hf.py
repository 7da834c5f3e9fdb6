"""A Hugging Face ``transformers`` causal LM, read from a local directory, as a text policy.

``TextConfig(model_path=DIR)`` (``--set model_path=DIR``) trains the model and tokenizer saved in
``DIR`` (``save_pretrained``) instead of the built-in ``TinyCausalLM``: the same sampler, losses,
run directory, resume and evaluation. Nothing is downloaded (``local_files_only``). Needs the
``text`` extra: ``pip install 'ascent[text]'``.

The loop asks three things of a model: ``model(tokens) -> logits [B, L, V]``, and for the learned
value baseline ``hidden(tokens) -> [B, L, H]`` with a ``value_head``; of a tokenizer, ``encode``,
``decode`` and the ``PAD`` / ``EOS`` ids. ``HFCausalLM`` and ``HFTokenizer`` give them.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ascent.errors import AscentError

__all__ = ["HFCausalLM", "HFTokenizer", "load_pretrained"]


class HFTokenizer:
    """A ``transformers`` tokenizer with the ids the sampler needs. A tokenizer without a padding
    token (GPT-2's) pads with its end-of-sequence token, as ``generate`` does."""

    def __init__(self, tokenizer: Any) -> None:
        if tokenizer.eos_token_id is None:
            raise AscentError("the tokenizer has no end-of-sequence token (eos_token); a completion could never end")
        self.tokenizer = tokenizer
        self.EOS = int(tokenizer.eos_token_id)
        self.PAD = int(tokenizer.pad_token_id) if tokenizer.pad_token_id is not None else self.EOS

    @property
    def vocab_size(self) -> int:
        return len(self.tokenizer)

    def encode(self, text: str) -> list[int]:
        return list(self.tokenizer.encode(text, add_special_tokens=False))

    def decode(self, ids: list[int]) -> str:
        """The text up to the first end of sequence."""
        if self.EOS in ids:
            ids = ids[: ids.index(self.EOS)]
        return str(self.tokenizer.decode([i for i in ids if i != self.PAD], skip_special_tokens=True))


class HFCausalLM(nn.Module):
    """A ``transformers`` causal LM as the text loop calls a model: logits ``[B, L, V]`` with the
    left padding masked out of attention, and a scalar value head on the last hidden layer. A
    padding token distinct from EOS is never a token to say: its logit is pinned far below the
    rest, as ``TinyCausalLM`` pins its own."""

    def __init__(self, lm: Any, pad: int, eos: int) -> None:
        super().__init__()
        self.lm = lm
        self.pad, self.eos = pad, eos
        width = int(lm.config.hidden_size)
        self.value_head = nn.Linear(width, 1)
        # transformers 5 names the KV cache argument and output `cache`; 4.x `past_key_values`
        self._cache_arg = "cache" if "cache" in inspect.signature(lm.forward).parameters else "past_key_values"

    def _mask(self, tokens: torch.Tensor) -> torch.Tensor:
        return (tokens != self.pad).long()

    @staticmethod
    def _positions(mask: torch.Tensor) -> torch.Tensor:
        """Positions that start at each row's first real token, as ``generate`` counts them: a
        left-padded prompt sits where the model saw text in pre-training, whatever the batch."""
        return (mask.cumsum(-1) - 1).clamp(min=0)

    def _pin_pad(self, logits: torch.Tensor) -> torch.Tensor:
        if self.pad == self.eos:
            return logits
        return logits.index_fill(-1, torch.tensor([self.pad], device=logits.device), -1e9)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        mask = self._mask(tokens)
        return self._pin_pad(self.lm(input_ids=tokens, attention_mask=mask, position_ids=self._positions(mask)).logits)

    def hidden(self, tokens: torch.Tensor) -> torch.Tensor:
        mask = self._mask(tokens)
        out = self.lm(input_ids=tokens, attention_mask=mask, position_ids=self._positions(mask),
                      output_hidden_states=True)
        return out.hidden_states[-1]

    def next_token_logits(self, tokens: torch.Tensor, cache: object) -> tuple[torch.Tensor, object]:
        """The sampler's incremental step with the model's KV cache: the prefix once, then one
        token per call (``model(tokens)[:, -1]``'s logits; tests/test_text_hf.py holds them to it)."""
        step = tokens if cache is None else tokens[:, -1:]
        mask = self._mask(tokens)
        out = self.lm(input_ids=step, attention_mask=mask, position_ids=self._positions(mask)[:, -step.shape[1]:],
                      use_cache=True, **{self._cache_arg: cache})
        return self._pin_pad(out.logits[:, -1]), getattr(out, self._cache_arg)


def load_pretrained(path: str | Path) -> tuple[HFCausalLM, HFTokenizer]:
    """The causal LM and tokenizer saved in the directory ``path``, from local files only."""
    path = Path(path).expanduser()
    if not path.is_dir():
        raise AscentError(f"model_path={str(path)!r} is not a directory; give the directory a model and its "
                          "tokenizer were saved to (save_pretrained)")
    try:
        from transformers import AutoModelForCausalLM, AutoTokenizer
    except ImportError:
        raise AscentError("model_path needs the transformers library: pip install 'ascent[text]'") from None
    try:
        tokenizer = HFTokenizer(AutoTokenizer.from_pretrained(path, local_files_only=True))
        lm = AutoModelForCausalLM.from_pretrained(path, local_files_only=True)
    except (OSError, ValueError) as e:
        raise AscentError(f"cannot load a causal LM and its tokenizer from {path} "
                          f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    return HFCausalLM(lm, tokenizer.PAD, tokenizer.EOS), tokenizer

"""A Hugging Face causal LM from a local directory as the text policy (``model_path``): a GPT-2 and
a character-level tokenizer are built and saved here (nothing downloaded), then trained, resumed
and evaluated as the built-in model is."""

from __future__ import annotations

import subprocess

import pytest
import torch
from conftest import ascent_bin

pytest.importorskip("transformers")

from ascent.algos import sequence  # noqa: E402
from ascent.errors import AscentError  # noqa: E402
from ascent.text import TextConfig, addition, sample, train_text  # noqa: E402
from ascent.text.hf import load_pretrained  # noqa: E402
from ascent.text.model import token_log_probs  # noqa: E402

ALPHABET = "0123456789+="


def _save_gpt2(path, pad: bool) -> None:
    """A 1-layer GPT-2 over single characters; ``pad``: a padding token of its own, else GPT-2's
    habit of padding with the end-of-sequence token."""
    from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers
    from transformers import GPT2Config, GPT2LMHeadModel, PreTrainedTokenizerFast

    specials = ["<eos>", "<pad>"] if pad else ["<eos>"]
    vocab = {t: i for i, t in enumerate([*ALPHABET, *specials])}  # ids unlike the built-in tokenizer's 0 and 1
    core = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<eos>"))
    core.pre_tokenizer = pre_tokenizers.Split(Regex("."), behavior="isolated")
    core.decoder = decoders.Fuse()
    tok = PreTrainedTokenizerFast(tokenizer_object=core, eos_token="<eos>", **({"pad_token": "<pad>"} if pad else {}))
    torch.manual_seed(0)
    config = GPT2Config(vocab_size=len(vocab), n_positions=24, n_embd=32, n_layer=1, n_head=2, resid_pdrop=0.0,
                        embd_pdrop=0.0, attn_pdrop=0.0, bos_token_id=vocab["<eos>"],
                        eos_token_id=vocab["<eos>"], pad_token_id=vocab["<pad>" if pad else "<eos>"])
    GPT2LMHeadModel(config).save_pretrained(path)
    tok.save_pretrained(path)


@pytest.fixture(scope="module", params=[True, False], ids=["own-pad", "pad-is-eos"])
def gpt2_dir(request, tmp_path_factory):
    path = tmp_path_factory.mktemp("gpt2")
    _save_gpt2(path, pad=request.param)
    return path


@pytest.fixture(scope="module")
def gpt2_eos_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("gpt2-eos")
    _save_gpt2(path, pad=False)
    return path


def test_a_local_model_samples_what_its_teacher_forced_pass_scores_and_its_cache_changes_nothing(gpt2_dir) -> None:
    model, tok = load_pretrained(gpt2_dir)
    model.eval()
    prompts = [tok.encode("12+3="), tok.encode("7+45=")]  # unequal lengths: left padding
    s = sample(model, prompts, 4, 8, generator=torch.Generator().manual_seed(0), pad=tok.PAD, eos=tok.EOS)
    assert (s.tokens[:, s.prompt_len:] == tok.EOS).any(1).sum() >= 2  # some completions end early: masks to check
    lp = token_log_probs(model, s.tokens, s.prompt_len, tok.EOS)
    assert torch.allclose(lp * s.mask, s.log_probs, atol=1e-5)  # the sampler's log-probs are the model's
    for row, m in zip(s.tokens[:, s.prompt_len:].tolist(), s.mask.tolist()):  # EOS counted, nothing after it
        end = row.index(tok.EOS) if tok.EOS in row else len(row) - 1
        assert m == [True] * (end + 1) + [False] * (len(row) - end - 1)
    plain = load_pretrained(gpt2_dir)[0].eval()
    plain.next_token_logits = None  # type: ignore[assignment,method-assign]  # forward() for every token
    u = sample(plain, prompts, 4, 8, generator=torch.Generator().manual_seed(0), pad=tok.PAD, eos=tok.EOS)
    assert torch.equal(u.tokens, s.tokens) and torch.allclose(u.log_probs, s.log_probs, atol=1e-5)
    # the KL to a frozen copy is zero at the start, the first ratio one
    batch = sequence.SequenceBatch(s.mask, s.log_probs, lp.detach(), torch.randn(8))
    _, metrics = sequence.loss(lp, batch, clip=0.2, kl_coef=0.04, norm="sequence")
    assert float(metrics["policy/kl_ref"]) == pytest.approx(0.0, abs=1e-6)
    assert float(metrics["policy/approx_kl"]) == pytest.approx(0.0, abs=1e-5)
    assert tok.decode(tok.encode("12+3") + [tok.EOS, *tok.encode("9")]) == "12+3"
    # left padding moves neither the positions nor the answer: a prompt alone and in a batch agree
    with torch.no_grad():
        alone = model(torch.tensor([tok.encode("7+4=")]))[0, -1]
        padded = model(torch.tensor([tok.encode("123+45="), [tok.PAD] * 3 + tok.encode("7+4=")]))[1, -1]
    assert torch.allclose(alone, padded, atol=1e-5)


def test_a_local_model_trains_and_evaluates_from_the_cli(gpt2_eos_dir, tmp_path) -> None:
    gpt2_dir = gpt2_eos_dir
    def cli(*args):
        return subprocess.run([ascent_bin(), *args], capture_output=True, text=True, timeout=300)

    out = str(tmp_path / "run")
    trained = cli("train", "reinforce_value", "text:addition", "--steps", "2", "--set", f"model_path={gpt2_dir}",
                  "--set", "warmup_steps=10", "--set", "eval_prompts=8", "--set", "prompts=4", "--set", "group=2",
                  "--out", out, "--quiet")
    assert trained.returncode == 0, trained.stderr
    assert f'model_path = "{gpt2_dir}"' in (tmp_path / "run" / "config.toml").read_text()
    evaluated = cli("eval", out, "--episodes", "6")
    assert evaluated.returncode == 0 and "held-out exact match" in evaluated.stdout, evaluated.stderr


def test_a_local_model_run_resumed_ends_where_the_uninterrupted_one_does(gpt2_dir, tmp_path) -> None:
    from safetensors.torch import load_file

    from ascent.text import resume_text

    cfg = TextConfig.for_estimator("grpo", model_path=str(gpt2_dir), updates=4, warmup_steps=10, eval_prompts=8,
                                   prompts=4, group=4, checkpoint_every=2)
    whole = train_text(cfg, tmp_path / "whole")
    train_text(TextConfig(**{**cfg.__dict__, "updates": 2}), tmp_path / "cut")
    resumed = resume_text(tmp_path / "cut", updates=4)
    assert resumed["accuracy"] == whole["accuracy"]
    a, b = load_file(str(tmp_path / "whole" / "model.safetensors")), load_file(str(tmp_path / "cut" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert any(k.startswith("lm.") for k in a) and "value_head.weight" in a


def test_a_model_path_that_is_not_a_model_is_one_clear_error(tmp_path) -> None:
    with pytest.raises(AscentError, match="is not a directory"):
        train_text(TextConfig(model_path=str(tmp_path / "missing"), updates=1), tmp_path / "a", task=addition())
    (tmp_path / "empty").mkdir()
    with pytest.raises(AscentError, match="cannot load a causal LM"):
        train_text(TextConfig(model_path=str(tmp_path / "empty"), updates=1), tmp_path / "b", task=addition())
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    bad = subprocess.run([ascent_bin(), "train", "grpo", "text:addition", "--set",
                          f"model_path={tmp_path / 'empty'}", "--out", str(tmp_path / "c")],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "cannot load" in bad.stderr and "Traceback" not in bad.stderr


def test_diagnose_takes_a_local_model_and_refuses_a_field_it_would_ignore(gpt2_eos_dir, tmp_path) -> None:
    """``ascent diagnose text:TASK --set model_path=DIR``: every estimator's statistics at the local
    model (the reference's EOS is the tokenizer's, not the built-in one's), and a --set field that
    diagnose does not use is one line, not silently dropped."""
    from ascent.text import TASKS
    from ascent.text.diagnose import DIAGNOSED, diagnose_task

    out = tmp_path / "d"  # partial credit: an untrained model's samples earn something, so no gradient is all zeros
    rows = diagnose_task(TASKS["addition-partial"](), out, warmup_steps=20, batches=2, prompts=2, group=4, model_path=str(gpt2_eos_dir))
    assert [r["estimator"] for r in rows] == list(DIAGNOSED)
    assert all(r["variance"] > 0 and -1 <= r["cosine"] <= 1 for r in rows)
    assert (out / "diagnostics.csv").exists() and (out / "diagnostics.png").exists()
    bad = subprocess.run([ascent_bin(), "diagnose", "text:addition", "--set", "lr=0.1",
                          "--out", str(tmp_path / "x")], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "model_path" in bad.stderr and "lr" in bad.stderr and "Traceback" not in bad.stderr

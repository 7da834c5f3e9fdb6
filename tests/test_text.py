"""Text generation as a policy: the sequence estimators against hand computations and an
independent loop, the KL to the reference at initialisation, the sampler's bookkeeping, and a
short run that improves a warmed-up model on addition."""

from __future__ import annotations

import csv
import math
import random

import pytest
import torch
from conftest import ascent_bin

from ascent.algos import sequence
from ascent.errors import AscentError
from ascent.returns import group_normalized_advantages, leave_one_out_advantages
from ascent.text import (
    TASKS,
    CharTokenizer,
    TextConfig,
    TinyCausalLM,
    addition,
    custom,
    partial_credit,
    reverse,
    sample,
    train_text,
)
from ascent.text.model import token_log_probs
from ascent.text.train import advantages


def test_rloo_advantages_match_a_hand_computation() -> None:
    rewards = torch.tensor([[1.0, 0.0, 0.0, 1.0], [3.0, 1.0, 2.0, 2.0]])
    # sample 0 of prompt 0: 1 - (0 + 0 + 1) / 3 = 2/3; sample 1: 0 - (1 + 0 + 1) / 3 = -2/3
    want = torch.tensor([[2 / 3, -2 / 3, -2 / 3, 2 / 3], [3 - 5 / 3, 1 - 7 / 3, 0.0, 0.0]])
    assert torch.allclose(leave_one_out_advantages(rewards), want)
    with pytest.raises(ValueError, match="G >= 2"):
        leave_one_out_advantages(torch.ones(3, 1))


def test_group_normalised_advantages_centre_and_scale_each_group() -> None:
    rewards = torch.tensor([[1.0, 0.0, 0.0, 0.0], [2.0, 2.0, 2.0, 2.0]])
    adv = group_normalized_advantages(rewards, eps=0.0 + 1e-12)
    assert torch.allclose(adv[0], torch.tensor([3.0, -1.0, -1.0, -1.0]) / math.sqrt(3.0), atol=1e-5)
    assert torch.equal(group_normalized_advantages(rewards)[1], torch.zeros(4))  # no signal in a uniform group
    assert torch.allclose(group_normalized_advantages(rewards, scale=False)[0], torch.tensor([0.75, -0.25, -0.25, -0.25]))


def _reference_grpo_loss(lp, old, ref, mask, adv, clip, beta, norm):
    """GRPO's objective written as loops over sequences and tokens, independently of the tensor code."""
    per_seq, total, count = [], 0.0, 0
    for i in range(len(lp)):
        terms = []
        for t in range(len(lp[i])):
            if not mask[i][t]:
                continue
            r = math.exp(lp[i][t] - old[i][t])
            surrogate = min(r * adv[i], max(min(r, 1 + clip), 1 - clip) * adv[i])
            d = ref[i][t] - lp[i][t]
            terms.append(surrogate - beta * (math.exp(d) - d - 1))
        per_seq.append(terms)
        total += sum(terms)
        count += len(terms)
    if norm == "sequence":
        return -sum(sum(x) / max(len(x), 1) for x in per_seq) / len(per_seq)
    if norm == "token":
        return -total / count
    return -sum(sum(x) for x in per_seq) / len(per_seq)


@pytest.mark.parametrize("norm", ["sequence", "token", "sum"])
def test_grpo_loss_equals_an_independent_loop_for_unequal_lengths(norm: str) -> None:
    g = torch.Generator().manual_seed(0)
    B, L = 6, 5
    lp = -torch.rand(B, L, generator=g) * 2
    old = lp + 0.3 * torch.randn(B, L, generator=g)  # ratios inside and outside the clip range
    ref = lp + 0.2 * torch.randn(B, L, generator=g)
    lengths = torch.tensor([1, 5, 3, 2, 4, 5])
    mask = torch.arange(L)[None, :] < lengths[:, None]
    adv = torch.randn(B, generator=g)
    batch = sequence.SequenceBatch(mask, old, ref, adv)
    got, metrics = sequence.loss(lp, batch, clip=0.2, kl_coef=0.04, norm=norm)
    want = _reference_grpo_loss(lp.tolist(), old.tolist(), ref.tolist(), mask.tolist(), adv.tolist(), 0.2, 0.04, norm)
    assert float(got) == pytest.approx(want, rel=1e-5)
    assert 0.0 < float(metrics["policy/clip_fraction"]) < 1.0


def test_unclipped_loss_is_reinforce_and_its_gradient_is_advantage_times_score() -> None:
    lp = torch.tensor([[-1.0, -2.0, -0.5], [-0.3, -0.7, -9.0]], requires_grad=True)
    mask = torch.tensor([[True, True, True], [True, True, False]])
    adv = torch.tensor([2.0, -1.0])
    loss, _ = sequence.loss(lp, sequence.SequenceBatch(mask, lp.detach(), lp.detach(), adv), 0.0, 0.0, "sum")
    loss.backward()
    # -(1/B) sum_i A_i sum_t log pi: each unmasked token's gradient is -A_i / B
    assert torch.allclose(lp.grad, torch.tensor([[-1.0, -1.0, -1.0], [0.5, 0.5, 0.0]]))


def test_kl_to_the_reference_is_zero_at_initialisation_and_the_first_ratio_is_one() -> None:
    torch.manual_seed(0)
    task = addition(2)
    tok = CharTokenizer(task.alphabet)
    model = TinyCausalLM(tok.vocab_size, max_len=16, d_model=32, layers=1)
    s = sample(model, [tok.encode("12+3="), tok.encode("7+45=")], 4, task.max_new, generator=torch.Generator().manual_seed(1))
    reference = TinyCausalLM(tok.vocab_size, max_len=16, d_model=32, layers=1)
    reference.load_state_dict(model.state_dict())
    lp = token_log_probs(model, s.tokens, s.prompt_len)
    with torch.no_grad():
        ref = token_log_probs(reference, s.tokens, s.prompt_len)
    batch = sequence.SequenceBatch(s.mask, s.log_probs, ref, torch.randn(8))
    _, metrics = sequence.loss(lp, batch, clip=0.2, kl_coef=0.04, norm="sequence")
    assert float(metrics["policy/kl_ref"]) == pytest.approx(0.0, abs=1e-6)
    assert float(metrics["policy/approx_kl"]) == pytest.approx(0.0, abs=1e-6)  # sampled log-probs are the model's
    assert torch.allclose(lp * s.mask, s.log_probs, atol=1e-5)
    # the loop samples in eval mode (torch's fused inference path) and trains in train mode: the
    # log-probs kept at sampling must still be the training forward's, or epoch 1's ratio is not 1
    model.eval()
    s = sample(model, [tok.encode("12+3="), tok.encode("7+45=")], 4, task.max_new, generator=torch.Generator().manual_seed(2))
    model.train()
    assert torch.allclose(token_log_probs(model, s.tokens, s.prompt_len) * s.mask, s.log_probs, atol=1e-5)


def test_samples_stop_at_their_end_of_sequence_and_mask_after_it() -> None:
    torch.manual_seed(0)
    tok = CharTokenizer("ab")
    model = TinyCausalLM(tok.vocab_size, max_len=12, d_model=16, layers=1)
    s = sample(model, [tok.encode("ab"), tok.encode("a")], 5, 6, generator=torch.Generator().manual_seed(0))
    assert s.tokens.shape[0] == 10 and s.prompt_len == 2
    for row, m in zip(s.tokens[:, 2:].tolist(), s.mask.tolist()):
        if tok.EOS in row:
            end = row.index(tok.EOS)
            assert m[: end + 1] == [True] * (end + 1) and not any(m[end + 1:])  # EOS counted, nothing after
            assert all(t == tok.PAD for t in row[end + 1:])
        else:
            assert all(m)
    assert tok.decode([3, 2, tok.EOS, 2]) == "ba"
    with pytest.raises(ValueError, match="not in the alphabet"):
        tok.encode("abc")


def test_the_samplers_entropy_is_the_policys_own_at_each_drawn_position() -> None:
    """Against a teacher-forced pass over the finished samples: -sum p log p of softmax(logits)
    at temperature 1 (whatever temperature drew them), 0 after each EOS."""
    torch.manual_seed(0)
    tok = CharTokenizer("ab")
    model = TinyCausalLM(tok.vocab_size, max_len=12, d_model=16, layers=1)
    s = sample(model, [tok.encode("ab"), tok.encode("b")], 4, 6, temperature=1.7,
               generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        logits = model(s.tokens[:, :-1])[:, s.prompt_len - 1:]
    for b in range(s.tokens.shape[0]):
        for t in range(s.mask.shape[1]):
            p = [math.exp(x) for x in torch.log_softmax(logits[b, t].double(), -1).tolist()]
            expected = -sum(q * math.log(q) for q in p if q > 0) if bool(s.mask[b, t]) else 0.0
            assert float(s.entropy[b, t]) == pytest.approx(expected, abs=1e-5)
    assert float(s.entropy[s.mask].min()) > 0


class _CachingLM(TinyCausalLM):
    """A model with the sampler's incremental step: its "cache" is the prefix seen so far, so the
    test can check what the sampler hands back to it each call."""

    def next_token_logits(self, tokens: torch.Tensor, cache: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        if cache is not None:  # the step before's sequence: the new one extends it by one token
            assert torch.equal(tokens[:, :-1], cache)
        self.calls = getattr(self, "calls", 0) + 1
        return self(tokens)[:, -1], tokens


def test_the_sampler_takes_a_models_incremental_step_and_draws_what_forward_draws() -> None:
    torch.manual_seed(0)
    tok = CharTokenizer("ab")
    plain = TinyCausalLM(tok.vocab_size, max_len=12, d_model=16, layers=1)
    caching = _CachingLM(tok.vocab_size, max_len=12, d_model=16, layers=1)
    caching.load_state_dict(plain.state_dict())
    prompts = [tok.encode("ab"), tok.encode("a")]
    a = sample(plain, prompts, 5, 6, generator=torch.Generator().manual_seed(0))
    b = sample(caching, prompts, 5, 6, generator=torch.Generator().manual_seed(0))
    assert caching.calls >= 1 and torch.equal(a.tokens, b.tokens) and torch.equal(a.log_probs, b.log_probs)


def test_tasks_score_exactly_and_keep_their_held_out_prompts_apart() -> None:
    rng = random.Random(0)
    task = addition(2)
    train = {p for p, _ in task.batch(300, rng)}
    held = {p for p, _ in task.batch(100, rng, held_out=True)}
    assert not train & held
    # the sum at the task's fixed width, digits + 1: one answer per prompt
    assert task.reward("12+30=", "042") == 1.0 and task.reward("12+30=", "42") == 0.0
    assert task.reward("57+45=", "102") == 1.0 and task.reward("12+30=", "041") == 0.0
    three = TASKS["addition3"]()
    assert three.reward("123+456=", "0579") == 1.0 and three.reward("999+999=", "1998") == 1.0
    assert three.reward("123+456=", "579") == 0.0 and three.max_new == 5  # four digits and the EOS
    rev = reverse(4)
    assert rev.reward("abcd>", "dcba") == 1.0 and rev.reward("abcd>", "abcd") == 0.0
    mine = custom("even", "0123456789", 2, lambda r, h: (str(r.randrange(10)), "0"), lambda p, c: float(c == "0"))
    assert mine.reward("3", "0") == 1.0


def test_partial_credit_scores_characters_in_place_and_keeps_exact_match_as_the_accuracy() -> None:
    task = TASKS["addition-partial"]()
    assert task.name == "addition2-partial"
    assert task.reward("7+91=", "098") == 1.0 and task.reward("7+91=", "099") == 2 / 3
    assert task.reward("7+91=", "98") == 0.0  # shifted: no digit in its place
    assert task.reward("7+91=", "09") == 2 / 3 and task.reward("7+91=", "0981") == 3 / 4  # length costs
    assert task.reward("7+91=", "") == 0.0
    assert task.correct("7+91=", "099") == 0.0 and task.correct("7+91=", "098") == 1.0
    assert TASKS["reverse-partial"]().reward("abcd>", "dcbb") == 3 / 4
    with pytest.raises(ValueError, match="no answer"):
        partial_credit(custom("free", "ab", 2, lambda r, h: ("a", "b"), lambda p, c: 0.0))


def test_baselines_of_each_estimator() -> None:
    rewards = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    state: dict[str, float] = {}
    ma = TextConfig(estimator="reinforce_ma", baseline_decay=0.5)
    assert torch.equal(advantages(rewards, ma, state, None), rewards.reshape(-1))  # baseline 0 before any batch
    assert state["baseline"] == pytest.approx(0.125)  # then it moves, after use
    assert torch.allclose(advantages(rewards, ma, state, None), rewards.reshape(-1) - 0.125)
    value = TextConfig(estimator="reinforce_value")
    assert torch.allclose(advantages(rewards, value, {}, torch.full((4,), 0.25)), rewards.reshape(-1) - 0.25)
    with pytest.raises(AscentError, match="estimator"):
        TextConfig(estimator="ppo")
    with pytest.raises(AscentError, match="at least 2 samples"):
        TextConfig(estimator="rloo", group=1)


def test_grpo_improves_a_warmed_up_model_on_addition(tmp_path) -> None:
    """A short run: from the same warm-up, GRPO's held-out exact match rises and the run directory
    has one episodes.csv row per sampled completion."""
    cfg = TextConfig.for_estimator("grpo", updates=60, eval_every=30, prompts=8, group=8, warmup_steps=500, seed=0)
    result = train_text(cfg, tmp_path / "g")
    assert result["accuracy"] > result["accuracy_before"]
    with open(tmp_path / "g" / "episodes.csv") as f:
        assert sum(1 for _ in csv.DictReader(f)) == 60 * 8 * 8
    with open(tmp_path / "g" / "updates.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 60 and {"policy/kl_ref", "policy/clip_fraction", "policy/entropy", "eval/accuracy"} <= set(rows[0])
    assert 0 < float(rows[0]["policy/entropy"]) < math.log(CharTokenizer(TASKS["addition"]().alphabet).vocab_size)
    with pytest.raises(AscentError, match="not empty"):
        train_text(cfg, tmp_path / "g")


def test_gradient_statistics_of_every_estimator_at_one_policy() -> None:
    from ascent.text.diagnose import DIAGNOSED, gradient_statistics

    torch.manual_seed(0)
    task = addition(1)
    tok = CharTokenizer(task.alphabet)
    model = TinyCausalLM(tok.vocab_size, max_len=12, d_model=16, layers=1)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    rows = gradient_statistics(model, task, batches=3, prompts=4, group=4, reference_batches=4)
    assert [r["estimator"] for r in rows] == list(DIAGNOSED)
    for r in rows:
        assert r["variance"] >= 0 and r["snr"] >= 0 and -1 <= r["cosine"] <= 1 and -1 <= r["bias_cosine"] <= 1
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())  # the policy is left as it was


def test_the_cli_trains_and_diagnoses_text_tasks(tmp_path) -> None:
    import subprocess

    run = subprocess.run([ascent_bin(), "train", "rloo", "text:reverse", "--steps", "3",
                          "--set", "warmup_steps=5", "--set", "eval_prompts=10", "--out", str(tmp_path / "r"),
                          "--quiet"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "held-out exact match" in run.stdout and (tmp_path / "r" / "model.safetensors").exists()
    bad = subprocess.run([ascent_bin(), "train", "ppo", "text:addition", "--out",
                          str(tmp_path / "x")], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "grpo" in bad.stderr and "Traceback" not in bad.stderr


def test_a_text_run_that_fails_before_its_first_update_leaves_no_directory(tmp_path) -> None:
    def broken(rng: random.Random, held_out: bool) -> tuple[str, str]:
        return "1+1=", "X"  # an answer outside the alphabet: the warm-up cannot encode it

    task = custom("broken", "0123456789+=", 3, broken, lambda p, c: 0.0)
    with pytest.raises(ValueError, match="not in the alphabet"):
        train_text(TextConfig(updates=2, warmup_steps=2), tmp_path / "b", task=task)
    assert not (tmp_path / "b").exists()


def _rows(path, drop=None):
    import csv

    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if drop is None:
        return rows
    i = rows[0].index(drop)
    return [r[:i] + r[i + 1:] for r in rows]


SHORT = {"updates": 6, "warmup_steps": 20, "eval_prompts": 20, "eval_every": 1, "checkpoint_every": 2,
         "task": "reverse", "prompts": 4, "group": 4}


def _train_killed_in_update(cfg: TextConfig, out, update: int, monkeypatch) -> None:
    """Train ``cfg`` into ``out`` and stop it with a KeyboardInterrupt at update ``update``'s
    held-out evaluation (after its samples are written, before its row and checkpoint)."""
    import ascent.text.train as text_train

    real, calls = text_train.accuracy, []

    def killed(*args, **kwargs):
        calls.append(1)
        if len(calls) == update + 1:  # the starting accuracy, then one per update
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(text_train, "accuracy", killed)
    with pytest.raises(KeyboardInterrupt):
        train_text(cfg, out)
    monkeypatch.setattr(text_train, "accuracy", real)


def _resumes_to_the_same_files(whole: dict, cut) -> None:
    """``cut``, resumed, ends with every file as the uninterrupted run ``whole`` has it."""
    from safetensors.torch import load_file

    from ascent.text import resume_text

    resumed = resume_text(cut)
    assert resumed["updates"] == whole["updates"] and resumed["accuracy"] == whole["accuracy"]
    assert _rows(whole["run_dir"] / "episodes.csv") == _rows(cut / "episodes.csv")
    assert _rows(whole["run_dir"] / "updates.csv", "time") == _rows(cut / "updates.csv", "time")
    a, b = load_file(str(whole["run_dir"] / "model.safetensors")), load_file(str(cut / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_text_run_killed_mid_update_resumes_to_the_same_files(tmp_path, monkeypatch) -> None:
    """Killed in the middle of update 5 (its samples already in episodes.csv), the run resumes from
    its update-4 checkpoint and ends with every file as the uninterrupted run has it."""


    cfg = TextConfig.for_estimator("grpo", **SHORT)
    whole = train_text(cfg, tmp_path / "whole")
    _train_killed_in_update(cfg, tmp_path / "cut", 5, monkeypatch)
    assert len(_rows(tmp_path / "cut" / "episodes.csv")) == 1 + 5 * 16  # update 5's samples were written
    _resumes_to_the_same_files(whole, tmp_path / "cut")
    assert (tmp_path / "cut" / "curves.png").stat().st_size > 10_000


def test_a_ctrl_c_saves_the_text_run_at_its_update_then_raises(tmp_path, monkeypatch, capsys) -> None:
    """A real SIGINT during update 3 (checkpoints fall every 2 updates): the run finishes that
    update, checkpoints it, and only then raises KeyboardInterrupt, unlocked; the resume ends with
    every file as the uninterrupted run has it."""
    import signal

    import ascent.text.train as text_train
    from ascent.rundir import RunLock

    cfg = TextConfig.for_estimator("grpo", **SHORT)
    whole = train_text(cfg, tmp_path / "whole")
    real, calls = text_train.accuracy, []

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 4:  # the starting accuracy, then update 1, 2 and 3's
            signal.raise_signal(signal.SIGINT)
        return real(*args, **kwargs)

    monkeypatch.setattr(text_train, "accuracy", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train_text(cfg, tmp_path / "cut")
    monkeypatch.setattr(text_train, "accuracy", real)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert f"stopped by SIGINT: checkpoint saved; continue with: ascent train --resume {tmp_path / 'cut'}" in (
        capsys.readouterr().err)
    assert len(_rows(tmp_path / "cut" / "updates.csv")) == 1 + 3  # update 3 done and saved, not lost
    RunLock(tmp_path / "cut").release()  # not left locked
    _resumes_to_the_same_files(whole, tmp_path / "cut")


def test_a_finished_text_run_resumed_changes_nothing_and_a_new_budget_extends_it(tmp_path, capsys) -> None:
    from ascent.text import resume_text

    run = train_text(TextConfig.for_estimator("rloo", **{**SHORT, "updates": 2}), tmp_path / "r")["run_dir"]
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    assert resume_text(run)["updates"] == 2
    assert "is finished" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
    # a kill between the final checkpoint and its readable copy: the resume mends what it left
    (run / "checkpoint.json").write_text("{}")
    (run / ".checkpoint.json.tmp").write_bytes(before["checkpoint.json"][:50])
    assert resume_text(run)["updates"] == 2
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
    assert resume_text(run, updates=3)["updates"] == 3
    assert len(_rows(run / "updates.csv")) == 1 + 3 and "updates = 3" in (run / "config.toml").read_text()
    with pytest.raises(AscentError, match="behind it"):
        resume_text(run, updates=1)


def test_the_cli_resumes_evaluates_and_plots_a_text_run(tmp_path) -> None:
    import subprocess

    def cli(*args):
        return subprocess.run([ascent_bin(), *args], capture_output=True, text=True, timeout=300)

    out = str(tmp_path / "g")
    assert cli("train", "grpo", "text:reverse", "--steps", "2", "--set", "warmup_steps=10", "--set", "eval_prompts=10",
               "--set", "prompts=4", "--set", "group=4", "--out", out, "--quiet").returncode == 0
    resumed = cli("train", "--resume", out, "--steps", "3", "--quiet")
    assert resumed.returncode == 0 and "in 3 updates" in resumed.stdout, resumed.stderr
    bad = cli("train", "--resume", out, "--set", "lr=1")
    assert bad.returncode == 2 and "--steps" in bad.stderr and "Traceback" not in bad.stderr
    evaluated = cli("eval", out, "--episodes", "12")
    assert evaluated.returncode == 0, evaluated.stderr
    assert "held-out exact match" in evaluated.stdout and "before," in evaluated.stdout
    for command, says in ((["diagnose", out], "ascent diagnose text:TASK"),
                          (["sweep", "grpo", "text:reverse", "--out", str(tmp_path / "s")], "trains control algorithms"),
                          (["tune", "grpo", "text:reverse", "--out", str(tmp_path / "t")], "trains control algorithms")):
        refused = cli(*command)
        assert refused.returncode == 2 and says in refused.stderr and "Traceback" not in refused.stderr, refused.stderr
    exported = cli("export", out, "-o", str(tmp_path / "x.onnx"))
    assert exported.returncode == 2 and "is a text run" in exported.stderr, exported.stderr
    filmed = cli("eval", out, "--video", str(tmp_path / "v"))
    assert filmed.returncode == 2 and "renders no frames" in filmed.stderr and not (tmp_path / "v").exists()
    plotted = cli("plot", out, "-o", str(tmp_path / "p.png"))
    assert plotted.returncode == 0 and (tmp_path / "p.png").exists(), plotted.stderr
    again = ("train", "grpo", "text:reverse", "--steps", "1", "--set", "warmup_steps=10", "--set", "eval_prompts=10",
             "--set", "prompts=4", "--set", "group=4", "--out", out, "--quiet")
    kept = cli(*again)
    assert kept.returncode == 2 and "not empty" in kept.stderr and "--force" in kept.stderr, kept.stderr
    replaced = cli(*again, "--force")
    assert replaced.returncode == 0 and "in 1 update " in replaced.stdout, replaced.stderr
    dropped = cli("train", "grpo", "text:reverse", "--device", "cuda", "--target", "0.5", "--out", str(tmp_path / "d"))
    assert dropped.returncode == 2 and "--device, --target: not for text tasks" in dropped.stderr, dropped.stderr
    assert "Traceback" not in dropped.stderr and not (tmp_path / "d").exists()


def test_a_text_run_stops_once_its_held_out_accuracy_reaches_the_target(tmp_path) -> None:
    from ascent.text import resume_text

    cfg = TextConfig.for_estimator("rloo", **{**SHORT, "updates": 40, "eval_every": 2, "stop_at_accuracy": 0.5})
    result = train_text(cfg, tmp_path / "s")
    assert result["accuracy"] >= 0.5 and result["updates"] < 40  # (reversing 4 letters is learnt in the warm-up)
    assert len(_rows(tmp_path / "s" / "updates.csv")) == 1 + result["updates"]
    assert resume_text(tmp_path / "s")["updates"] == result["updates"]  # finished: nothing more to train


def test_warmup_until_stops_at_the_first_check_past_the_accuracy() -> None:
    from ascent.text import accuracy, supervised_warmup

    task = addition()
    tok = CharTokenizer(task.alphabet)
    probe = [p for p, _ in task.batch(200, random.Random(30_000 + 0))]  # the warm-up's own probe, seed 0

    def warmed(steps: int, until: float = 0.0) -> tuple[TinyCausalLM, int]:
        torch.manual_seed(0)
        model = TinyCausalLM(tok.vocab_size, max_len=24)
        return model, supervised_warmup(model, tok, task, steps, seed=0, until=until)

    early, taken = warmed(1000, until=0.05)
    assert 0 < taken < 1000 and taken % 25 == 0
    assert accuracy(early, tok, task, probe) >= 0.05
    # the checks draw nothing from the training's random streams: the same steps without them agree
    same, _ = warmed(taken)
    assert all(torch.equal(a, b) for a, b in zip(early.state_dict().values(), same.state_dict().values()))
    before, _ = warmed(taken - 25)
    assert accuracy(before, tok, task, probe) < 0.05
    with pytest.raises(AscentError, match="warmup_until"):
        TextConfig(warmup_until=1.5)


def test_a_baseline_at_the_success_rate_can_raise_the_variance() -> None:
    # the text tutorial's worked case: two actions, the right one at probability 0.8, reward 1 for it.
    # Exact expectation over both outcomes of g = (R - b) grad log pi(a), by autograd.
    logits = torch.tensor([math.log(0.8), math.log(0.2)], requires_grad=True)
    scores = [torch.autograd.grad(torch.log_softmax(logits, 0)[a], logits)[0] for a in (0, 1)]
    probs, rewards = (0.8, 0.2), (1.0, 0.0)

    def variance(b: float) -> float:
        g = [(r - b) * s for r, s in zip(rewards, scores)]
        mean = sum(p * gi for p, gi in zip(probs, g))
        return float(sum(p * (gi - mean).square().sum() for p, gi in zip(probs, g)))

    assert variance(0.8) / variance(0.0) == pytest.approx(9.0)  # "9 times"
    best = min((variance(b / 100), b / 100) for b in range(101))[1]
    norms = [float(s.square().sum()) for s in scores]
    b_star = sum(p * r * n for p, r, n in zip(probs, rewards, norms)) / sum(p * n for p, n in zip(probs, norms))
    assert best == pytest.approx(b_star, abs=0.01) and b_star == pytest.approx(0.2)


def test_torch_threads_applies_to_a_text_run(tmp_path) -> None:
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        train_text(TextConfig(updates=1, warmup_steps=2, eval_prompts=5, torch_threads=1), tmp_path / "one")
        assert torch.get_num_threads() == 1
        torch.set_num_threads(2)
        train_text(TextConfig(updates=1, warmup_steps=2, eval_prompts=5), tmp_path / "default")
        assert torch.get_num_threads() == 2  # 0: left as torch has it
    finally:
        torch.set_num_threads(before)
    with pytest.raises(AscentError, match="torch_threads"):
        TextConfig(torch_threads=-1)


def test_anneal_lr_decays_linearly_and_a_resumed_run_keeps_the_schedule(tmp_path, monkeypatch) -> None:
    """``anneal_lr``: update k of U trains at lr * (1 - (k - 1) / U), recorded in updates.csv, and a
    run killed in update 3 resumes from its update-2 checkpoint on the same schedule, to the same files."""
    from ascent.text import resume_text

    cfg = TextConfig.for_estimator("rloo", **{**SHORT, "updates": 4, "lr": 1e-3, "anneal_lr": True})
    whole = train_text(cfg, tmp_path / "whole")["run_dir"]
    rows = list(csv.DictReader(open(whole / "updates.csv")))
    assert [float(r["train/lr"]) for r in rows] == pytest.approx([1e-3, 7.5e-4, 5e-4, 2.5e-4], rel=1e-12)
    flat = train_text(TextConfig.for_estimator("rloo", **{**SHORT, "updates": 4, "lr": 1e-3}), tmp_path / "flat")
    assert {float(r["train/lr"]) for r in csv.DictReader(open(flat["run_dir"] / "updates.csv"))} == {1e-3}

    _train_killed_in_update(cfg, tmp_path / "cut", 3, monkeypatch)
    resume_text(tmp_path / "cut")
    assert _rows(whole / "updates.csv", "time") == _rows(tmp_path / "cut" / "updates.csv", "time")


def test_ascent_report_compares_text_runs_by_their_last_held_out_accuracy(tmp_path) -> None:
    from ascent.report import report

    short = {**SHORT, "updates": 4, "eval_every": 2}
    for name, estimator, seed in (("grpo/s0", "grpo", 0), ("grpo/s1", "grpo", 1), ("rloo/s0", "rloo", 0)):
        train_text(TextConfig.for_estimator(estimator, **{**short, "seed": seed}), tmp_path / name)
    last = {d: float(list(csv.DictReader(open(tmp_path / d / "updates.csv")))[-1]["eval/accuracy"])
            for d in ("grpo/s0", "grpo/s1", "rloo/s0")}
    text = report([tmp_path / "grpo", tmp_path / "rloo"], out=tmp_path / "rep")
    assert "IQM final held-out accuracy" in text and "text:" in text
    rows = {r["group"]: r for r in csv.DictReader(open(tmp_path / "rep" / "report.csv"))}
    assert float(rows["grpo"]["mean"]) == pytest.approx((last["grpo/s0"] + last["grpo/s1"]) / 2)
    assert float(rows["rloo"]["mean"]) == pytest.approx(last["rloo/s0"])
    assert (tmp_path / "rep" / "report.png").stat().st_size > 10_000


def test_a_text_run_of_several_seeds_is_reported_plotted_and_resumed_as_one(tmp_path) -> None:
    import subprocess

    def cli(*args):
        return subprocess.run([ascent_bin(), *args], capture_output=True, text=True, timeout=300)

    out = tmp_path / "m"
    first = cli("train", "rloo", "text:reverse", "--seeds", "2", "--seed", "3", "--steps", "2", "--set", "warmup_steps=10",
                "--set", "eval_prompts=10", "--set", "prompts=4", "--set", "group=4", "--out", str(out), "--quiet")
    assert first.returncode == 0 and first.stdout.count("in 2 updates") == 2, first.stderr
    assert sorted(p.name for p in out.iterdir()) == ["seed_3", "seed_4", "seeds.json"]
    reported = cli("report", str(out))
    assert reported.returncode == 0 and "| m | text:" in reported.stdout and " 2 | " in reported.stdout, reported.stderr
    assert cli("plot", str(out), "-o", str(tmp_path / "p.png")).returncode == 0 and (tmp_path / "p.png").exists()
    # a run stopped before its second seed's first checkpoint: that seed is trained from the start
    for p in (out / "seed_4").iterdir():
        p.unlink()
    resumed = cli("train", "--resume", str(out), "--steps", "3", "--quiet")
    assert resumed.returncode == 0 and resumed.stdout.count("in 3 updates") == 2, resumed.stderr
    config = (out / "seed_4" / "config.toml").read_text()
    assert "seed = 4" in config and "updates = 3" in config and (out / "seed_4" / "model.safetensors").exists()
    again = cli("train", "rloo", "text:reverse", "--seeds", "2", "--steps", "1", "--out", str(out))
    assert again.returncode == 2 and "--force" in again.stderr

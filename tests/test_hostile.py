"""The library used as a hostile user would: every mistake is one line on stderr, exit status 2, no
traceback, and no file changed that should not be."""

from __future__ import annotations

import json
import multiprocessing
import os
import random
import re
import signal
import stat
import subprocess
import time
from pathlib import Path

import pytest
import torch
from conftest import ascent_bin, real_ascent_bin
from safetensors.torch import load_file, save_file

import ascent
import ascent.kernels as kernels
from ascent.checkpoint import load_tensors, save_tensors
from ascent.errors import AscentError

# a short PPO run on Gymnasium's CartPole: ~20 updates of 512 steps, a checkpoint after each
SHORT = ["ppo", "CartPole-v1", "--steps", "10240", "--seed", "3", "--quiet", "--target", "1e9", "--preset", "none",
         "--set", "num_envs=4", "--set", "num_steps=128", "--set", "minibatch_size=128", "--set", "epochs=2",
         "--set", "checkpoint_every=1"]


def cli(*args: str, cwd: Path | None = None, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([ascent_bin(), *args], capture_output=True, text=True, cwd=cwd, env=env)


def one_line_error(p: subprocess.CompletedProcess, *words: str) -> str:
    """The run failed the way a user mistake must: status 2, one 'error:' line naming the problem,
    no traceback."""
    assert p.returncode == 2, (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr, p.stderr
    errors = [line for line in p.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1, p.stderr  # (progress notes and the env library's own warnings may precede it)
    for w in words:
        assert w in errors[0], errors[0]
    return errors[0]


def snapshot(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("finished") / "run"
    p = cli("train", *SHORT, "--out", str(run))
    assert p.returncode == 0, p.stderr
    return run


# 1 --------------------------------------------------------------------------------------------

def test_force_refuses_a_directory_holding_other_files(tmp_path: Path) -> None:
    d = tmp_path / "p"
    (d / "data").mkdir(parents=True)
    (d / "thesis.tex").write_text("x")
    (d / "config.toml").write_text("a=1")
    before = snapshot(d)
    one_line_error(cli("train", "ppo", "CartPole-v1", "--steps", "100", "--out", str(d), "--force"),
                   "--force refuses", "thesis.tex", "data/")
    assert snapshot(d) == before and (d / "data").is_dir()


def test_force_replaces_an_ascent_run(finished_run: Path, tmp_path: Path) -> None:
    import shutil

    d = tmp_path / "again"
    shutil.copytree(finished_run, d)
    p = cli("train", *SHORT[:-2], "--set", "checkpoint_every=0", "--steps", "1024", "--out", str(d), "--force")
    assert p.returncode == 0, p.stderr
    assert json.loads((d / "checkpoint.json").read_text())["counters"]["steps"] == 1024


# 2, 3 -----------------------------------------------------------------------------------------

def test_resuming_a_finished_run_changes_nothing(finished_run: Path) -> None:
    before = snapshot(finished_run)
    p = cli("train", "--resume", str(finished_run), "--quiet")
    assert p.returncode == 0, p.stderr
    assert "is finished" in p.stderr and "nothing changed" in p.stderr
    assert snapshot(finished_run) == before


def test_resuming_a_run_killed_inside_its_last_writes_mends_what_the_kill_left(finished_run: Path,
                                                                              tmp_path: Path) -> None:
    import shutil

    # a kill between the final checkpoint and its readable copy: checkpoint.json one checkpoint
    # behind, and the half-written temporary file of the copy left beside it
    d = tmp_path / "cut"
    shutil.copytree(finished_run, d)
    want = snapshot(finished_run)
    behind = json.loads((d / "checkpoint.json").read_text())
    behind["counters"].update(finished="", updates=behind["counters"]["updates"] - 1)
    (d / "checkpoint.json").write_text(json.dumps(behind, indent=1))
    (d / ".checkpoint.json.tmp").write_bytes(want["checkpoint.json"][:100])
    (d / ".model.json.tmp").write_bytes(b"{")
    p = cli("train", "--resume", str(d), "--quiet")
    assert p.returncode == 0 and "is finished" in p.stderr, p.stderr
    assert snapshot(d) == want


def test_resume_takes_a_new_step_budget_and_refuses_other_settings(finished_run: Path, tmp_path: Path) -> None:
    import shutil

    d = tmp_path / "ext"
    shutil.copytree(finished_run, d)
    before = snapshot(d)
    one_line_error(cli("train", "--resume", str(d), "--seed", "4"), "--resume", "seed")
    one_line_error(cli("train", "--resume", str(d), "--set", "lr=1e-3"), "--resume", "overrides")
    one_line_error(cli("train", "a2c", "--resume", str(d)), "is a ppo run")
    one_line_error(cli("train", "--resume", str(d), "--steps", "1000"), "does not extend")
    assert snapshot(d) == before
    p = cli("train", "--resume", str(d), "--steps", "12288", "--quiet")
    assert p.returncode == 0, p.stderr
    assert "step budget 10,240 -> 12,288" in p.stderr
    assert json.loads((d / "checkpoint.json").read_text())["counters"]["steps"] == 12288
    assert "total_steps = 12288" in (d / "config.toml").read_text()


# 4, 5, 6 --------------------------------------------------------------------------------------

@pytest.mark.parametrize("args, words", [
    (["--set", "num_steps=100000000000", "--steps", "100"], ["num_steps", "GiB"]),
    (["--set", "hidden_sizes=[100000000000]"], ["hidden_sizes", "GiB"]),
    (["--seed", "-1"], ["seed=-1"]),
    (["--seed", "99999999999999999999999"], ["seed="]),
    (["--set", "hidden_sizes=64"], ["write hidden_sizes=[64]"]),
    (["--set", "lr=0x10"], ["decimal"]),
])
def test_bad_sizes_and_seeds_are_refused_before_anything_is_written(args: list[str], words: list[str],
                                                                     tmp_path: Path) -> None:
    one_line_error(cli("train", "ppo", "CartPole-v1", *args, "--out", str(tmp_path / "r")), *words)
    assert not (tmp_path / "r").exists()


def test_a_run_that_fails_before_its_first_update_leaves_no_directory(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent)}
    one_line_error(cli("train", "ppo", "hostile_envs:StepRaises-v0", "--out", str(tmp_path / "r"), env=env),
                   "StepRaises-v0", "RuntimeError", "step 1")
    assert not (tmp_path / "r").exists()


def test_an_env_whose_reset_raises_is_named_once_in_one_line(tmp_path: Path) -> None:
    # a Discrete env's probe is reset too, to see whether its info holds an action mask: that reset
    # failing must leave the naming to the vector env's own, not become a traceback
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent)}
    one_line_error(cli("train", "ppo", "hostile_envs:ResetRaises-v0", "--out", str(tmp_path / "r"), env=env),
                   "ResetRaises-v0", "raised RuntimeError in reset() at step 0", "the simulator is not running")
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(("env_id", "words"), [
    ("MaskAllowsNothing-v0", "at step 1 allows no action in a state that is not terminal"),
    ("MaskWrongLength-v0", "has 3 entries, and the action space needs 2"),
    ("MaskOnlyAtReset-v0", "gave no info['action_mask'] at step 1"),
])
def test_an_env_whose_action_mask_breaks_its_contract_is_named(env_id: str, words: str, tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent)}
    one_line_error(cli("train", "ppo", f"hostile_envs:{env_id}", "--out", str(tmp_path / "r"), env=env), env_id, words)
    assert not (tmp_path / "r").exists()


def test_env_kwargs_are_recorded_as_a_resume_reads_them_back(tmp_path: Path) -> None:
    import numpy as np

    # a tuple or a NumPy value became a TypeError at config.toml (a tuple) or at the model's JSON after
    # the whole run (an array); now each is the list or number a resume reads back, from the start
    run = ascent.train("ppo", "ascent/MaskedPick-v0", steps=256, out=tmp_path / "r", progress=False,
                       env_kwargs={"nvec": np.array([3, 3]), "horizon": np.int64(4)},
                       overrides={"num_envs": 1, "num_steps": 256})
    assert "env_kwargs = {nvec = [3, 3], horizon = 4}" in (tmp_path / "r" / "config.toml").read_text()
    assert run.config.env_kwargs == {"nvec": [3, 3], "horizon": 4}
    for bad, words in [({1, 2}, "(set) cannot be recorded"), (None, "leave it out for its default")]:
        with pytest.raises(AscentError, match=re.escape(words)):
            ascent.train("ppo", "CartPole-v1", steps=256, out=tmp_path / "bad", progress=False,
                         env_kwargs={"x": bad})
        assert not (tmp_path / "bad").exists()


def test_complete_episodes_of_an_env_that_never_ends_stop_naming_a_time_limit(tmp_path: Path,
                                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    from ascent import rollout

    monkeypatch.setattr(rollout, "LONGEST_EPISODE", 2_000)  # 100,000 steps in use: the same check, sooner
    with pytest.raises(AscentError, match="ran 2,000 steps without ending.*max_episode_steps=N"):
        ascent.train("reinforce", "hostile_envs:Endless-v0", out=tmp_path / "r", progress=False)
    assert not (tmp_path / "r").exists()
    # the fix the message names
    run = ascent.train("reinforce", "hostile_envs:Endless-v0", env_kwargs={"max_episode_steps": 50}, episodes=4,
                       out=tmp_path / "r", progress=False)
    assert run.episode_returns == [50.0] * 4  # a reward of 1 a step, cut at 50 steps


def test_evaluating_on_an_env_that_never_ends_stops_naming_a_time_limit(tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    # PPO trains on fixed-length rollouts, so it trains here; evaluation waits for episodes to end
    from ascent import rollout

    run = ascent.train("ppo", "hostile_envs:Endless-v0", steps=256, out=tmp_path / "r", progress=False,
                       overrides={"num_envs": 2, "num_steps": 128, "minibatch_size": 64})
    monkeypatch.setattr(rollout, "LONGEST_EPISODE", 2_000)
    with pytest.raises(AscentError, match="ran 2,000 steps without ending; an evaluation waits.*max_episode_steps=N"):
        ascent.evaluate(run.run_dir, episodes=2)
    with pytest.raises(AscentError, match="an evaluation waits"):  # and eval_every, within a run
        ascent.train("ppo", "hostile_envs:Endless-v0", steps=256, out=tmp_path / "e", progress=False,
                     overrides={"num_envs": 2, "num_steps": 128, "minibatch_size": 64, "eval_every": 128})


# 7, 8 -----------------------------------------------------------------------------------------

@pytest.fixture
def small_tmpfs(tmp_path: Path):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("this machine does not let the tests mount a tmpfs")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_full_disk_is_one_line_keeps_the_last_checkpoint_and_resumes_exactly(small_tmpfs: Path,
                                                                             tmp_path: Path) -> None:
    full = tmp_path / "full"
    assert cli("train", *SHORT, "--out", str(full)).returncode == 0
    filler = small_tmpfs / "filler"
    run = small_tmpfs / "run"
    # leave room for the config, a few CSV rows and one checkpoint, not two
    free = os.statvfs(small_tmpfs).f_bavail * os.statvfs(small_tmpfs).f_frsize
    filler.write_bytes(b"\0" * (free - 180_000))
    p = cli("train", *SHORT, "--out", str(run))
    line = one_line_error(p, "No space left on device")
    assert "intact" in line or "cannot write" in line
    assert not [f for f in run.iterdir() if f.name.endswith(".tmp")]
    load_tensors(run / "checkpoint", "checkpoint")  # the previous checkpoint is readable
    filler.unlink()
    p = cli("train", "--resume", str(run), "--quiet")
    assert p.returncode == 0, p.stderr
    rows = [r.split(",")[:4] for r in (full / "episodes.csv").read_text().splitlines()]
    assert [r.split(",")[:4] for r in (run / "episodes.csv").read_text().splitlines()] == rows


def test_read_only_directory_is_one_line_everywhere(small_tmpfs: Path, finished_run: Path) -> None:
    import shutil

    shutil.copytree(finished_run, small_tmpfs / "run")
    if subprocess.run(["mount", "-o", "remount,ro", str(small_tmpfs)], capture_output=True).returncode:
        pytest.skip("this machine does not let the tests remount a tmpfs read-only")
    one_line_error(cli("train", "ppo", "CartPole-v1", "--out", str(small_tmpfs / "new")), "Read-only")
    one_line_error(cli("train", "--resume", str(small_tmpfs / "run"), "--steps", "20000"), "Read-only")
    one_line_error(cli("plot", str(small_tmpfs / "run")), "Read-only")
    one_line_error(cli("export", str(small_tmpfs / "run"), "--format", "torchscript", "-o",
                       str(small_tmpfs / "run" / "policy.pt")), "Read-only")


# 9 --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("env_id, words", [
    ("WrongShape-v0", ["shape (5,)", "step 1", "(3,)", "observation"]),
    ("WrongDtype-v0", ["dtype", "step 1", "observation"]),
    ("WrongResetShape-v0", ["reset observation", "shape (5,)"]),
    ("StringReward-v0", ["reward", "str", "step 1"]),
])
def test_a_malformed_env_is_named_with_its_step_and_field(env_id: str, words: list[str], tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent)}
    one_line_error(cli("train", "ppo", f"hostile_envs:{env_id}", "--steps", "256", "--out", str(tmp_path / "r"),
                       env=env), env_id, *words)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("body, words", [
    ("raise ImportError('no simulator here')", ["raised ImportError", "no simulator here"]),
    ("import sys; sys.exit(3)", ["sys.exit(3)"]),
])
def test_an_env_module_that_fails_on_import_is_one_line(body: str, words: list[str], tmp_path: Path) -> None:
    (tmp_path / "badenv.py").write_text(body + "\n")
    one_line_error(cli("train", "ppo", "badenv:Bad-v0", "--out", str(tmp_path / "r"), cwd=tmp_path), *words)


# 10, 11, 12 -----------------------------------------------------------------------------------

def _retamper(path: Path, edit) -> None:
    """Rewrite a safetensors file's ascent metadata with ``edit(meta)`` (its tensor hash still holds)."""
    tensors = load_file(str(path))
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        meta = json.loads(f.metadata()["ascent"])
    edit(meta)
    save_file(tensors, str(path), metadata={"ascent": json.dumps(meta)})


def test_tampered_model_metadata_is_one_line(finished_run: Path, tmp_path: Path) -> None:
    import shutil

    d = tmp_path / "m"
    shutil.copytree(finished_run, d)
    _retamper(d / "model.safetensors", lambda m: m.update(obs_dim="abc"))
    for args in (["eval", str(d)], ["export", str(d), "-o", str(tmp_path / "p.onnx")]):
        one_line_error(cli(*args), "obs_dim")


def test_nan_weights_in_a_model_are_refused(finished_run: Path, tmp_path: Path) -> None:
    import shutil

    d = tmp_path / "nan"
    shutil.copytree(finished_run, d)
    tensors, meta = load_tensors(d / "model", "model")
    tensors["actor.0.weight"][0, 0] = float("nan")
    for k in ("format", "version", "sha256"):
        meta.pop(k)
    save_tensors(d / "model", tensors, meta, "model")
    one_line_error(cli("eval", str(d)), "non-finite")


def _tamper_checkpoint(d: Path, how: str) -> None:
    tensors, meta = load_tensors(d / "checkpoint", "checkpoint")
    for k in ("format", "version", "sha256"):
        meta.pop(k)
    if how == "float64":
        tensors = {k: v.double() if k.startswith("policy.") else v for k, v in tensors.items()}
    elif how == "string step":
        meta["counters"]["steps"] = "lots"
    elif how == "no rng":
        tensors.pop("rng.torch")
    elif how == "negative rows":
        meta["rows"]["episodes"] = -5
    save_tensors(d / "checkpoint", tensors, meta, "checkpoint")


@pytest.mark.parametrize("how", ["float64", "string step", "no rng", "negative rows"])
def test_tampered_checkpoint_is_refused_and_nothing_changes(how: str, finished_run: Path, tmp_path: Path) -> None:
    import shutil

    d = tmp_path / "c"
    shutil.copytree(finished_run, d)
    _tamper_checkpoint(d, how)
    before = snapshot(d)
    one_line_error(cli("train", "--resume", str(d), "--steps", "20000"), "checkpoint")
    assert snapshot(d) == before


def test_export_never_writes_over_a_run_file(finished_run: Path) -> None:
    before = (finished_run / "model.safetensors").read_bytes()
    one_line_error(cli("export", str(finished_run), "--format", "torchscript", "-o",
                       str(finished_run / "model.safetensors")), "run's own files")
    assert (finished_run / "model.safetensors").read_bytes() == before


# 13 -------------------------------------------------------------------------------------------

def _fresh_kernels(monkeypatch: pytest.MonkeyPatch, cache: Path) -> None:
    monkeypatch.setattr(kernels, "_loaded", None)
    monkeypatch.setattr(kernels, "_failed", False)
    monkeypatch.setenv("ASCENT_KERNEL_CACHE", str(cache))


@pytest.mark.parametrize("planted", [b"", b"\x7fELF not really a library" * 100])
def test_a_planted_or_empty_cached_library_is_rebuilt_not_loaded(planted: bytes, monkeypatch: pytest.MonkeyPatch,
                                                                 tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    cache = tmp_path / "cache"
    _fresh_kernels(monkeypatch, cache)
    good = kernels._compile()
    assert good is not None
    good.write_bytes(planted)
    _fresh_kernels(monkeypatch, cache)
    assert kernels.load() is not None  # rebuilt, and the real library
    assert "rebuilding the compiled kernels" in capsys.readouterr().err
    assert good.read_bytes() != planted


def test_a_cache_others_can_write_is_not_used(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                              capsys: pytest.CaptureFixture) -> None:
    cache = tmp_path / "cache"
    cache.mkdir()
    cache.chmod(0o777)
    _fresh_kernels(monkeypatch, cache)
    assert kernels.load() is None
    assert "writable by other users" in capsys.readouterr().err
    assert not list(cache.glob("*.so"))
    assert stat.S_IMODE(cache.stat().st_mode) == 0o777


# 14 -------------------------------------------------------------------------------------------

def test_a_run_directory_in_use_is_refused(tmp_path: Path) -> None:
    d = tmp_path / "busy"
    long = [a if a != "10240" else "2000000" for a in SHORT]
    proc = subprocess.Popen([real_ascent_bin(), "train", *long, "--out", str(d)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while not (d / "checkpoint.safetensors").exists() and time.time() < deadline:
            time.sleep(0.05)
        one_line_error(cli("train", "--resume", str(d)), "in use by another ascent process")
        one_line_error(cli("train", *SHORT, "--out", str(d)), str(d))
        one_line_error(cli("train", *SHORT, "--out", str(d), "--force"), "in use")
    finally:
        proc.kill()
        proc.wait()


# fault injection ------------------------------------------------------------------------------

FAULT_ARGS = dict(steps=6144, seed=3, target=1e9, preset=None, progress=False,
                  overrides={"num_envs": 4, "num_steps": 128, "minibatch_size": 128, "epochs": 2,
                             "checkpoint_every": 1})


def _train(out: str, curves: bool = True) -> None:
    torch.set_num_threads(1)
    ascent.train("ppo", "CartPole-v1", out=out, curves=curves, **FAULT_ARGS)  # type: ignore[arg-type]


def _resume(out: str, curves: bool = True) -> None:
    torch.set_num_threads(1)
    ascent.train("ppo", resume=out, progress=False, curves=curves)


def _comparable(d: Path) -> dict[str, object]:
    """Every file of a run, with the wall-time columns and counter left out."""
    out: dict[str, object] = {}
    for p in sorted(d.iterdir()):
        if p.name == "checkpoint.json":  # the readable copy, which must match the checkpoint
            meta = json.loads(p.read_text())
            meta["counters"].pop("train_seconds")
            out[p.name] = meta
        elif p.name.endswith(".csv"):
            lines = [line.split(",") for line in p.read_text().splitlines()]
            drop = {i for i, h in enumerate(lines[0]) if h in ("time", "train/steps_per_second")}
            out[p.name] = [[c for i, c in enumerate(row) if i not in drop] for row in lines]
        elif p.name == "checkpoint.safetensors":
            tensors, meta = load_tensors(d / "checkpoint", "checkpoint")
            meta["counters"].pop("train_seconds")
            out[p.name] = ({k: v.tolist() for k, v in tensors.items()}, meta)
        elif p.name == "curves.png":
            out[p.name] = p.stat().st_size > 0  # its legend names the run directory, which differs here
        else:
            out[p.name] = p.read_bytes()
    return out


def test_sigkill_at_twenty_moments_then_resume_gives_the_uninterrupted_files(tmp_path: Path) -> None:
    fork = multiprocessing.get_context("fork")  # torch is imported already: each child starts in ms

    def run(target, out: Path, kill_at: float | None = None) -> tuple[float, float]:
        """(seconds until the first checkpoint, until the end), or kill at ``kill_at``."""
        # no curves.png: it is drawn from the CSVs compared here, and drawing it would be most
        # of each short run's time
        p = fork.Process(target=target, args=(str(out), False))
        t0 = time.perf_counter()
        p.start()
        first = None
        while p.is_alive():
            now = time.perf_counter() - t0
            if first is None and (out / "checkpoint.safetensors").exists():
                first = now
            if kill_at is not None and now >= kill_at:
                os.kill(p.pid, signal.SIGKILL)
                break
            time.sleep(0.002)
        p.join()
        return first or 0.0, time.perf_counter() - t0

    run(_train, tmp_path / "warm-up")  # a fresh clone's first run also builds the compiled kernels
    full = tmp_path / "full"
    first, end = run(_train, full)
    want = _comparable(full)
    rng = random.Random(20)
    # Twenty kills over every phase (the last writes included), then more in the first half until
    # ten have landed mid-run. Each moment is drawn from the span the runs take *now*: a busy machine
    # stretches or shrinks each run differently from the one timed, and the test is about resuming,
    # not about timing.
    tries, interrupted = 0, 0
    while tries < 20 or (interrupted < 10 and tries < 80):
        share = rng.random() if tries < 20 else rng.random() / 2
        moment = first + share * (end - first)
        cut = tmp_path / f"cut{tries}"
        tries += 1
        checkpointed, ended = run(_train, cut, kill_at=moment)
        if checkpointed:
            first = min(first, checkpointed)
        if ended < moment:  # it finished before its kill: runs go quicker now than the timed one did
            end = max(first, min(end, ended))
        if not (cut / "checkpoint.safetensors").exists():
            first = max(first, min(moment, end))  # the first checkpoint comes later now than timed
            continue  # killed before its first checkpoint: nothing to resume
        # the checkpoint's own metadata, not checkpoint.json: that readable copy is written just after
        # it, so a kill between the two leaves the copy one checkpoint behind (or absent, at the first)
        interrupted += not load_tensors(cut / "checkpoint", "checkpoint")[1]["counters"].get("finished")
        run(_resume, cut)
        assert _comparable(cut) == want, f"kill at {moment:.3f} s of {end:.3f} s"
    assert interrupted >= 10  # ten kills landed mid-run, not after it had finished

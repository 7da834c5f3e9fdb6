"""Reproducibility, exact resume after SIGKILL, atomic files, safe loading, bad env data, signals."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import ascent_bin, real_ascent_bin
from safetensors.torch import load_file

import ascent
from ascent.checkpoint import load_tensors, save_tensors
from ascent.errors import AscentError


def episode_rows(run_dir):
    return [line.split(",")[:4] for line in (run_dir / "episodes.csv").read_text().splitlines()]


def weights(run_dir):
    return load_file(run_dir / "model.safetensors")


def assert_same_weights(a, b):
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


@pytest.mark.parametrize("algo, budget", [("reinforce", ["--episodes", "60"]), ("ppo", ["--steps", "8192"])])
def test_same_seed_same_numbers(algo, budget, tmp_path, cli_env):
    for name in ("a", "b"):
        p = subprocess.run([ascent_bin(), "train", algo, "CartPole-v1", *budget, "--seed", "3", "--quiet",
                            "--out", str(tmp_path / name)], capture_output=True, text=True, env=cli_env)
        assert p.returncode == 0, p.stderr
    assert episode_rows(tmp_path / "a") == episode_rows(tmp_path / "b")
    assert_same_weights(tmp_path / "a", tmp_path / "b")


@pytest.mark.parametrize("algo, budget, every", [
    ("reinforce", ["--episodes", "240"], "3"),
    ("ppo", ["--steps", "100000"], "5"),  # long enough to be still running 0.4 s after a checkpoint
])
def test_sigkill_then_resume_equals_uninterrupted(algo, budget, every, tmp_path, cli_env):
    common = [algo, "CartPole-v1", *budget, "--seed", "7", "--quiet", "--set", f"checkpoint_every={every}",
              "--target", "1e9"]
    full = tmp_path / "full"
    p = subprocess.run([ascent_bin(), "train", *common, "--out", str(full)], capture_output=True, text=True, env=cli_env)
    assert p.returncode == 0, p.stderr

    cut = tmp_path / "cut"
    proc = subprocess.Popen([real_ascent_bin(), "train", *common, "--out", str(cut)], env=cli_env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while not (cut / "checkpoint.safetensors").exists() and time.time() < deadline:
        time.sleep(0.02)
    time.sleep(0.4)  # somewhere after a checkpoint, mid-collection or mid-update
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (cut / "model.safetensors").exists(), "the run finished before it could be killed"

    p = subprocess.run([ascent_bin(), "train", "--resume", str(cut), "--quiet"], capture_output=True, text=True,
                       env=cli_env)
    assert p.returncode == 0, p.stderr
    assert "exact environment state" in p.stderr
    assert episode_rows(full) == episode_rows(cut)
    assert_same_weights(full, cut)


WRITER = r"""
import sys, torch
from pathlib import Path
from ascent.checkpoint import save_tensors
stem = Path(sys.argv[1])
i = 0
while True:
    i += 1
    save_tensors(stem, {"w": torch.full((4_000_000,), float(i))}, {"i": i}, "checkpoint")
    print(i, flush=True)
"""


def test_killed_writer_leaves_a_readable_file(tmp_path):
    stem = tmp_path / "ck"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(stem)], stdout=subprocess.PIPE, text=True)
    for _ in range(3):
        proc.stdout.readline()  # at least two complete versions exist
    time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    tensors, meta = load_tensors(stem, "checkpoint")
    assert float(tensors["w"][0]) == meta["i"] == float(tensors["w"][-1])


def test_truncated_altered_and_foreign_files_are_refused(tmp_path):
    stem = tmp_path / "model"
    save_tensors(stem, {"a": torch.arange(100.0)}, {"x": 1}, "model")
    path = stem.with_suffix(".safetensors")
    good = path.read_bytes()

    path.write_bytes(good[: len(good) - 50])
    with pytest.raises(AscentError, match="truncated|cannot be read"):
        load_tensors(stem, "model")

    altered = bytearray(good)
    altered[-8] ^= 0xFF
    path.write_bytes(bytes(altered))
    with pytest.raises(AscentError, match="checksum"):
        load_tensors(stem, "model")

    path.write_bytes(good)
    with pytest.raises(AscentError, match="not an ascent checkpoint"):
        load_tensors(stem, "checkpoint")

    save_tensors(stem, {"a": torch.zeros(3)}, {}, "model")
    blob = path.read_bytes().replace(b'\\"version\\": 1', b'\\"version\\": 99')
    path.write_bytes(blob)
    with pytest.raises(AscentError, match="version 99"):
        load_tensors(stem, "model")


def test_load_refuses_a_pickle(tmp_path):
    (tmp_path / "model.safetensors").write_bytes(b"\x80\x04\x95" + os.urandom(64))
    with pytest.raises(AscentError):
        ascent.load(tmp_path)


def test_nan_observation_stops_with_env_and_step(tmp_path):
    with pytest.raises(AscentError, match=r"non-finite observation at step 7, env index 0"):
        ascent.train("ppo", "user_envs:NaNObs-v0", steps=1000, out=tmp_path / "n", progress=False,
                     overrides={"num_steps": 16, "minibatch_size": 16, "num_envs": 1})


def test_sigterm_saves_and_resumes(tmp_path, cli_env):
    out = tmp_path / "t"
    proc = subprocess.Popen([real_ascent_bin(), "train", "ppo", "CartPole-v1", "--steps", "400000", "--quiet",
                             "--target", "1e9", "--out", str(out)], env=cli_env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not (out / "updates.csv").exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert f"ascent train --resume {out}" in stderr
    for name in ("checkpoint.safetensors", "model.safetensors", "curves.png"):
        assert (out / name).exists()
    meta = json.loads((out / "checkpoint.json").read_text())
    assert 0 < meta["counters"]["steps"] < 400_000


TWO_RUNS = """
import sys, ascent
out, mode = sys.argv[1], sys.argv[2]
for k, steps in ((0, 50_000_000), (1, 2048)):
    run = ascent.train("ppo", "CartPole-v1", seed=k, steps=steps, target=None, out=f"{out}/run{k}", progress=False,
                       curves=False, on_signal=mode)
    print("returned", k, run.stop_reason, flush=True)
"""


@pytest.mark.parametrize("sig, mode", [(signal.SIGINT, "raise"), (signal.SIGTERM, "raise"), (signal.SIGINT, "return")])
def test_a_signal_saves_the_run_then_acts_as_it_would_on_the_script(sig, mode, tmp_path, cli_env):
    """A script training runs one after another: a Ctrl-C saves the run in training, then raises
    KeyboardInterrupt (a SIGTERM ends the process), so the next run never starts; with
    on_signal="return" the run comes back stopped and the script goes on."""
    proc = subprocess.Popen([sys.executable, "-c", TWO_RUNS, str(tmp_path), mode], env=cli_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    def updates_done() -> int:  # updates.csv is made before the loop (and its handlers) starts: wait for a row
        path = tmp_path / "run0" / "updates.csv"
        return len(path.read_text().splitlines()) - 1 if path.exists() else 0

    deadline = time.time() + 120
    while updates_done() < 1 and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=120)
    name = signal.Signals(sig).name
    assert f"stopped by {name}: checkpoint saved" in stderr, stderr
    assert (tmp_path / "run0" / "checkpoint.safetensors").exists()
    steps = json.loads((tmp_path / "run0" / "checkpoint.json").read_text())["counters"]["steps"]
    assert 0 < steps < 50_000_000
    if mode == "return":
        assert proc.returncode == 0, stderr
        assert stdout.splitlines() == [f"returned 0 stopped by {name}", "returned 1 step budget 2,048 reached"]
        return
    assert not (tmp_path / "run1").exists() and "returned" not in stdout
    if sig == signal.SIGINT:
        assert proc.returncode in (-signal.SIGINT, 130) and stderr.rstrip().endswith("KeyboardInterrupt"), stderr
    else:
        assert proc.returncode == -signal.SIGTERM, stderr
    resumed = ascent.train("ppo", resume=tmp_path / "run0", steps=steps + 2048, progress=False, curves=False)
    assert resumed.steps >= steps + 2048


SEEDS_IN_TURN = """
import sys
from ascent.multiseed import train_seeds
train_seeds("ppo", "CartPole-v1", 2, steps=20_000_000, target=None, out=sys.argv[1], workers=1, progress=False,
            curves=False)
print("returned", flush=True)
"""


def test_a_ctrl_c_to_seeds_trained_in_turn_saves_the_seed_names_the_whole_and_stops(tmp_path, cli_env):
    proc = subprocess.Popen([sys.executable, "-c", SEEDS_IN_TURN, str(tmp_path / "m")], env=cli_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    updates = tmp_path / "m" / "seed_0" / "updates.csv"
    deadline = time.time() + 120
    while (not updates.exists() or len(updates.read_text().splitlines()) < 2) and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert f"every seed continues with: ascent train --resume {tmp_path / 'm'}" in stderr, stderr
    assert stderr.rstrip().endswith("KeyboardInterrupt") and "returned" not in stdout, stderr
    assert (tmp_path / "m" / "seed_0" / "checkpoint.safetensors").exists()
    assert not (tmp_path / "m" / "seed_1" / "updates.csv").exists()  # the next seed never started


def test_on_signal_takes_raise_or_return(tmp_path):
    with pytest.raises(AscentError, match="on_signal='stop'"):
        ascent.train("ppo", "CartPole-v1", steps=64, out=tmp_path / "r", progress=False, on_signal="stop")
    assert not (tmp_path / "r").exists()


def test_async_envs_leave_the_trainers_own_sigterm_handling_alone(tmp_path):
    """Gymnasium builds one env in the trainer to read the spaces: the workers' SIGTERM setting
    must not stick to the trainer (a Pool that later terminates its forks would hang)."""
    before = signal.getsignal(signal.SIGTERM)
    ascent.train("ppo", "CartPole-v1", steps=256, out=tmp_path / "a", progress=False, curves=False,
                 overrides={"env_backend": "gymnasium", "vector_mode": "async", "num_envs": 2, "num_steps": 64,
                            "minibatch_size": 64, "epochs": 1})
    assert signal.getsignal(signal.SIGTERM) == before


@pytest.mark.parametrize("processes", ["vector_mode=async", "env_workers=2"])
def test_sigterm_to_the_whole_process_group_with_env_processes_saves_and_resumes(processes, tmp_path, cli_env):
    """kill -- -PGID (a scheduler's stop) reaches the env worker processes too (the async vector
    env's, or env_workers'): they leave it to the trainer, which checkpoints and closes them,
    instead of dying and breaking the env mid-step."""
    out = tmp_path / "g"
    proc = subprocess.Popen([real_ascent_bin(), "train", "ppo", "CartPole-v1", "--steps", "2000000", "--quiet",
                             "--target", "none", "--set", "env_backend=gymnasium", "--set", processes,
                             "--set", "num_envs=2", "--set", "minibatch_size=64", "--out", str(out)],
                            env=cli_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.time() + 120
    while not (out / "updates.csv").exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)
    os.killpg(proc.pid, signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in stderr, stderr
    assert "checkpoint saved" in stderr and (out / "checkpoint.safetensors").exists()
    steps = json.loads((out / "checkpoint.json").read_text())["counters"]["steps"]
    assert 0 < steps < 2_000_000
    resumed = subprocess.run([ascent_bin(), "train", "--resume", str(out), "--steps", str(steps + 640), "--quiet"],
                             env=cli_env, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr


@pytest.mark.parametrize("env_id, sets", [
    ("CartPole-v1", {"env_backend": "gymnasium", "vector_mode": "async"}),  # each env in its own process
    ("InvertedPendulum-v5", {"env_workers": 2}),  # its second env in a worker, as the MuJoCo presets step theirs
    # contacts, and a reward read from body positions the last step derived (copying only the
    # integration state, qpos, qvel, act, warm start and ctrl, fails here from update 3)
    ("Ant-v5", {"env_workers": 1}),
    # the emulator, the no-op and max-pool wrapper's frames, the frame stack, lives; async, as the preset
    ("ALE/Breakout-v5", {"num_steps": 64, "minibatch_size": 64, "epochs": 1}),
    # the game's fields, lists of enemies among them, and its RandomState
    ("MinAtar/Seaquest-v1", {"num_steps": 64, "minibatch_size": 64, "epochs": 1}),
    # a toy-text grid's state and RNG, its action mask appended to the observation (and passed
    # through the normaliser), on the compiled sampler and step
    ("Taxi-v4", {}),
    # Blackjack's hands (lists of cards) and the shown card's strings, a Tuple observation flattened
    ("Blackjack-v1", {}),
    # a frame stack's frames (its deque), as each env had them
    ("CartPole-v1", {"env_backend": "gymnasium", "frame_stack": 3}),
    # an image stack: the frames' deque under the wrapper that lays them along the channels
    ("MinAtar/Breakout-v1", {"frame_stack": 2, "num_steps": 64, "minibatch_size": 64, "epochs": 1}),
])
def test_a_run_resumes_with_the_exact_env_state(env_id, sets, tmp_path, capsys):
    pytest.importorskip("mujoco" if env_id.endswith("-v5") and not env_id.startswith("ALE") else "gymnasium")
    sets = {"num_envs": 2, "num_steps": 128, "minibatch_size": 128, "epochs": 2, "normalize_obs": True,
            "scale_rewards": True, **sets}
    if env_id.startswith(("ALE", "MinAtar")):
        sets = {k: v for k, v in sets.items() if k != "normalize_obs"}  # frames: the preset's own scaling
    kw = {"seed": 3, "steps": 1024, "target": None, "progress": False, "overrides": sets}
    ascent.train("ppo", env_id, out=tmp_path / "full", **kw)
    ascent.train("ppo", env_id, out=tmp_path / "cut", stop_at_steps=512, **kw)
    ascent.train("ppo", resume=tmp_path / "cut", progress=False)
    assert "with the exact environment state" in capsys.readouterr().err
    timing = ("time", "train/steps_per_second")

    def updates(run):
        rows = [line.split(",") for line in (run / "updates.csv").read_text().splitlines()]
        keep = [i for i, name in enumerate(rows[0]) if name not in timing]
        return [[row[i] for i in keep] for row in rows]

    assert updates(tmp_path / "full") == updates(tmp_path / "cut")  # every loss, from the same rollouts
    assert episode_rows(tmp_path / "full") == episode_rows(tmp_path / "cut")
    assert_same_weights(tmp_path / "full", tmp_path / "cut")


def test_resume_without_copyable_env_state_starts_fresh_episodes(tmp_path, capsys, monkeypatch):
    # a user's env: its state is its own
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "docs" / "examples"))
    sets = {"vector_mode": "async", "num_envs": 2, "num_steps": 128, "minibatch_size": 128, "epochs": 1}
    ascent.train("ppo", "corridor:Corridor-v0", seed=0, steps=1024, out=tmp_path / "r", progress=False,
                 overrides=sets, stop_at_steps=512)
    run = ascent.train("ppo", resume=tmp_path / "r", progress=False)
    assert run.steps == 1024
    assert "cannot be copied, so collection starts fresh episodes" in capsys.readouterr().err


def test_observation_normalisation_is_saved_and_applied_by_load(tmp_path):
    run = ascent.train("ppo", "Pendulum-v1", seed=0, steps=2048, out=tmp_path / "n", progress=False,
                       overrides={"normalize_obs": True, "scale_rewards": True, "num_steps": 512,
                                  "minibatch_size": 128, "epochs": 1})
    agent = ascent.load(run.run_dir)
    norm = agent.policy.obs_norm
    assert float(norm.count) > 2000 and float(norm.var.min()) > 0.01 and float(norm.mean.abs().max()) > 0.01
    obs = torch.tensor([[0.3, -0.9, 4.0]])
    expected = agent.policy.dist(norm.normalize(obs)).mode
    torch.testing.assert_close(torch.as_tensor(agent.act(obs.numpy(), deterministic=True)), expected)
    assert not torch.allclose(agent.policy.dist(obs).mode, expected)  # the normaliser matters

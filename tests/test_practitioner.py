"""The practitioner's path: envs given every way users hold one, stopping rules, the names SB3 users
bring, callbacks, plots and reports that say what they show, and tuning."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest
import tomllib
from conftest import ascent_bin

import ascent
from ascent.errors import AscentError

FAST = {"num_envs": 2, "num_steps": 128, "minibatch_size": 128, "epochs": 2}


def _cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([ascent_bin(), *args], capture_output=True, text=True, cwd=cwd)


def test_env_as_factory_spec_and_kwargs_are_recorded(tmp_path: Path) -> None:
    run = ascent.train("ppo", env=lambda: gym.make("CartPole-v1", sutton_barto_reward=True), steps=512,
                       out=tmp_path / "factory", overrides=FAST, progress=False, preset=None)
    text = (run.run_dir / "config.toml").read_text()
    assert text.startswith("# env made by the Python factory") and 'env_id = "CartPole-v1"' in text
    p = _cli("train", "--resume", str(run.run_dir), "--steps", "1024")
    assert p.returncode == 2 and "made by a Python factory" in p.stderr
    factory = lambda: gym.make("CartPole-v1", sutton_barto_reward=True)  # noqa: E731
    assert ascent.train("ppo", resume=run.run_dir, env=factory, steps=1024, progress=False).steps == 1024
    spec = ascent.train("ppo", env=gym.spec("CartPole-v1"), steps=512, out=tmp_path / "spec", overrides=FAST,
                        progress=False, preset=None)
    assert tomllib.loads((spec.run_dir / "config.toml").read_text())["env_id"] == "CartPole-v1"
    kw = ascent.train("ppo", "CartPole-v1", env_kwargs={"sutton_barto_reward": True}, steps=512,
                      out=tmp_path / "kw", overrides=FAST, progress=False, preset=None)
    saved = tomllib.loads((kw.run_dir / "config.toml").read_text())
    assert saved["env_kwargs"] == {"sutton_barto_reward": True}
    # the rerun from config.toml is exact: same episodes, with the kwargs applied (Sutton-Barto
    # rewards are 0 per step and -1 at the fall, so returns are <= 0)
    again = ascent.train("ppo", "CartPole-v1", config=kw.run_dir / "config.toml", out=tmp_path / "again",
                         progress=False)
    rows = lambda d: [r[:4] for r in csv.reader(open(d / "episodes.csv"))]  # noqa: E731
    assert rows(kw.run_dir) == rows(again.run_dir)
    assert all(float(r[2]) <= 0 for r in rows(kw.run_dir)[1:])


def test_a_bad_env_object_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(AscentError, match="not an env instance"):
        ascent.train("ppo", env=gym.make("CartPole-v1"), out=tmp_path / "x", progress=False)
    with pytest.raises(AscentError, match="returned int, not a gymnasium.Env"):
        ascent.train("ppo", env=lambda: 3, out=tmp_path / "y", progress=False)
    with pytest.raises(AscentError, match="making env CartPole-v1 raised TypeError"):
        ascent.train("ppo", "CartPole-v1", env_kwargs={"no_such_argument": 1}, out=tmp_path / "z", progress=False)
    assert not (tmp_path / "x").exists() and not (tmp_path / "z").exists()


def test_target_none_trains_to_the_budget_and_a_threshold_stop_says_so(tmp_path: Path) -> None:
    stopped = ascent.train("ppo", "CartPole-v1", out=tmp_path / "auto", progress=False)
    assert stopped.solved and "registered reward threshold" in stopped.stop_reason
    assert "--target none" in stopped.stop_reason
    full = ascent.train("ppo", "CartPole-v1", target=None, steps=stopped.steps + 8192, out=tmp_path / "none",
                        progress=False)
    assert full.stop_reason.startswith("step budget") and full.steps >= stopped.steps + 8192
    p = _cli("train", "ppo", "CartPole-v1", "--target", "none", "--steps", "2048", "--out", str(tmp_path / "cli"),
             "--quiet")
    assert p.returncode == 0 and "step budget" in p.stdout, p.stderr
    p = _cli("train", "ppo", "CartPole-v1", "--target", "lots", "--out", str(tmp_path / "bad"))
    assert p.returncode == 2 and "target='lots'" in p.stderr


@pytest.mark.parametrize("sb3, ours", [("learning_rate", "lr"), ("n_steps", "num_steps"),
                                       ("batch_size", "minibatch_size"), ("n_epochs", "epochs"),
                                       ("n_envs", "num_envs"),
                                       ("net_arch", r"hidden_sizes .* critic of its own widths critic_hidden_sizes")])
def test_sb3_names_are_mapped_in_the_error(sb3: str, ours: str) -> None:
    with pytest.raises(AscentError, match=f"ascent calls it {ours}"):
        ascent.make_config("ppo", "CartPole-v1", {sb3: "1"})


def test_on_update_sees_every_update_and_can_stop_the_run(tmp_path: Path) -> None:
    seen: list[ascent.UpdateEvent] = []

    def stop_after_three(event: ascent.UpdateEvent) -> bool:
        seen.append(event)
        return event.update < 3

    run = ascent.train("ppo", "CartPole-v1", steps=100_000, out=tmp_path / "cb", overrides=FAST, progress=False,
                       preset=None, on_update=stop_after_three)
    assert [e.update for e in seen] == [1, 2, 3] and run.updates == 3
    assert run.stop_reason == "stopped by on_update"
    assert {"loss/policy", "loss/value", "policy/entropy"} <= set(seen[-1].metrics)
    assert seen[-1].steps == 3 * 256 and seen[-1].run_dir == run.run_dir
    resumed = ascent.train("ppo", resume=run.run_dir, steps=1024, progress=False)  # resumable
    assert resumed.updates == 4


def test_version_and_config_explain_every_field() -> None:
    p = _cli("--version")
    assert p.returncode == 0 and p.stdout.strip() == f"ascent {ascent.__version__}"
    from ascent.config import describe

    for algo in ("reinforce", "a2c", "ppo", "trpo"):
        fields, _, presets = describe(algo).partition("\n\n")
        for line in fields.splitlines()[1:]:
            assert len(line.split(None, 2)) == 3, f"{algo}: no meaning for {line.split()[0]}"
        assert presets.startswith(f"presets shipped for {algo}") and "CartPole-v1" in presets


def test_config_for_an_env_is_the_file_that_reruns_what_train_would_use(tmp_path: Path) -> None:
    """``ascent config ALGO ENV`` prints, as a --config file, exactly the config ``ascent train ALGO
    ENV`` resolves, headed by the preset it comes from, the fields that preset changes and its
    notes; a pair without a preset says so, and names the preset a misspelt id was meant for."""
    from ascent.config import fresh_config

    for algo, env_id, preset in (("ppo", "LunarLander-v3", "ppo-LunarLander-v3.toml"),
                                 ("ppo", "ALE/Breakout-v5", "ppo-atari.toml"),
                                 ("trpo", "Hopper-v5", "trpo-Hopper-v5.toml"), ("reinforce", "Acrobot-v1", None)):
        p = _cli("config", algo, env_id)
        assert p.returncode == 0, p.stderr
        path = tmp_path / f"{algo}-{env_id.replace('/', '-')}.toml"
        path.write_text(p.stdout)
        assert fresh_config(algo, env_id, config=path) == fresh_config(algo, env_id)
        head = p.stdout.split("\n#\n")[0].replace("\n# ", " ")
        if preset is None:
            assert "no preset ships for this pair" in head and "(a preset ships" not in head
        else:
            assert f"the shipped preset {preset}" in head and "source:" in p.stdout
    assert "which sets num_envs, num_steps, epochs, gae_lambda, gamma, ent_coef." in _cli(
        "config", "ppo", "LunarLander-v3").stdout.replace("\n# ", " ")
    near = _cli("config", "ppo", "Lunarlander-v3").stdout.replace("\n# ", " ")
    assert "no preset ships for this pair" in near and "(a preset ships for LunarLander-v3)" in near
    assert _cli("config", "reinforce", "text:addition").stdout.startswith("reinforce text config fields")
    wrong = _cli("config", "ppo", "text:addition")
    assert wrong.returncode == 2 and wrong.stderr.count("\n") == 1 and "ppo does not train" in wrong.stderr


def test_plot_writes_beside_the_first_run_and_report_refuses_mixed_envs(tmp_path: Path) -> None:
    a = ascent.train("ppo", "CartPole-v1", steps=1024, out=tmp_path / "a", overrides=FAST, progress=False,
                     preset=None)
    b = ascent.train("ppo", "Acrobot-v1", steps=1024, out=tmp_path / "b", overrides=FAST, progress=False,
                     preset=None)
    p = _cli("plot", str(a.run_dir), str(b.run_dir), "--x", "steps", cwd=tmp_path)
    assert p.returncode == 0 and p.stdout.strip() == str(tmp_path / "a-compare.png")
    assert (tmp_path / "a-compare.png").stat().st_size > 0 and not (tmp_path / "curves.png").exists()
    p = _cli("report", str(a.run_dir), str(b.run_dir), "-o", str(tmp_path / "rep"))
    assert p.returncode == 2 and "different envs" in p.stderr and "--group-by env" in p.stderr
    p = _cli("report", str(a.run_dir), str(b.run_dir), "--group-by", "env", "-o", str(tmp_path / "rep"))
    assert p.returncode == 0, p.stderr
    assert "no interval: 1 run" in p.stdout and "P(row > column)" not in p.stdout.split("|")[0]


def test_tune_finds_a_config_at_least_as_good_as_the_defaults(tmp_path: Path) -> None:
    pytest.importorskip("optuna")
    from ascent.tune import tune

    space = tmp_path / "space.toml"
    space.write_text("[lr]\nlow = 1e-4\nhigh = 3e-2\nlog = true\n[epochs]\nlow = 1\nhigh = 8\n")
    result = tune("ppo", "CartPole-v1", 4, tmp_path / "t", space=space, steps=2048)
    trials = result["trials"]
    assert len(trials) == 4 and len({(t["lr"], t["epochs"]) for t in trials}) == 4  # four different configs
    assert trials[0]["lr"] == ascent.make_config("ppo", "CartPole-v1").lr  # trial 0 is the defaults
    assert result["best_score"] >= result["default_score"]
    best = tomllib.loads((tmp_path / "t" / "best.toml").read_text())
    assert {"lr", "epochs"} <= set(best) and "env_id" not in best
    for name in ("trials.csv", "report.md", "trials.png"):
        assert (tmp_path / "t" / name).exists()
    run = ascent.train("ppo", "CartPole-v1", preset=tmp_path / "t" / "best.toml", steps=512,
                       out=tmp_path / "rerun", progress=False)
    assert run.config.lr == pytest.approx(best["lr"])


def test_tune_and_sweep_hold_the_fields_and_env_kwargs_they_are_given_fixed(tmp_path: Path) -> None:
    pytest.importorskip("optuna")
    space = tmp_path / "space.toml"
    space.write_text("[lr]\nlow = 1e-4\nhigh = 3e-2\nlog = true\n")
    fixed = ["--set", "num_envs=2", "--set", "num_steps=128", "--set", "minibatch_size=64",
             "--env-kwargs", "sutton_barto_reward=true"]
    p = _cli("tune", "ppo", "CartPole-v1", "--trials", "2", "--steps", "512", "--space", str(space), *fixed,
             "--out", str(tmp_path / "t"))
    assert p.returncode == 0, p.stderr
    best = tomllib.loads((tmp_path / "t" / "best.toml").read_text())
    assert best["num_envs"] == 2 and best["env_kwargs"] == {"sutton_barto_reward": True}  # the preset keeps them
    for trial in ("trial_0", "trial_1"):  # the defaults' trial too
        config = tomllib.loads((tmp_path / "t" / "trials" / trial / "seed_0" / "config.toml").read_text())
        assert config["num_steps"] == 128 and config["env_kwargs"] == {"sutton_barto_reward": True}
    p = _cli("tune", "ppo", "CartPole-v1", "--space", str(space), "--set", "lr=0.01", "--out", str(tmp_path / "u"))
    assert p.returncode == 2 and "lr is both fixed" in p.stderr and not (tmp_path / "u").exists()
    p = _cli("sweep", "ppo", "CartPole-v1", "--grid", "lr=1e-3", "--seeds", "1", "--steps", "256", *fixed,
             "--out", str(tmp_path / "s"))
    assert p.returncode == 0, p.stderr
    config = tomllib.loads(next((tmp_path / "s").rglob("config.toml")).read_text())
    assert config["num_envs"] == 2 and config["env_kwargs"] == {"sutton_barto_reward": True}


def test_wandb_logs_offline_into_the_run_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    run = ascent.train("ppo", "CartPole-v1", steps=1024, out=tmp_path / "wb", overrides={**FAST, "wandb": True},
                       progress=False, preset=None)
    runs = list((run.run_dir / "wandb").glob("offline-run-*"))
    assert len(runs) == 1 and any(p.suffix == ".wandb" for p in runs[0].iterdir())
    p = _cli("train", "ppo", "CartPole-v1", "--steps", "512", "--out", str(run.run_dir), "--force", "--quiet")
    assert p.returncode == 0, p.stderr  # W&B's folder is ascent's own: --force may clear it


@pytest.mark.parametrize("algo", ["a2c", "ppo"])
def test_anneal_lr_decays_the_learning_rate_linearly(algo: str, tmp_path: Path) -> None:
    # lr * (1 - progress), progress the fraction of total_steps collected before the update's own
    # rollout (CleanRL's convention: the first update steps at the full lr)
    lr, total, batch = 1e-3, 4096, 1024
    run = ascent.train(algo, "CartPole-v1", steps=total, target=None, preset=None, progress=False,
                       overrides={"anneal_lr": True, "lr": lr, "num_envs": 4, "num_steps": 256}, out=tmp_path / algo)
    with open(run.run_dir / "updates.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == total // batch
    for row in rows:
        assert float(row["train/lr"]) == pytest.approx(lr * (1 - (int(row["step"]) - batch) / total), rel=1e-6)
    assert float(rows[-1]["train/lr"]) == pytest.approx(lr / 4)


def test_every_shipped_preset_is_a_valid_config_found_by_its_name() -> None:
    """A preset with a misspelt field or a bad value fails here, not at a user's first run; and
    ``preset="auto"`` finds each one from its (algo, env) name."""
    from importlib import resources

    from ascent.config import make_config, preset_path

    files = sorted(p for p in (resources.files("ascent") / "presets").iterdir() if p.name.endswith(".toml"))
    assert len(files) >= 20
    for path in files:
        algo, env = path.name[:-len(".toml")].split("-", 1)
        suite_game = {"atari": "ALE/Pong-v5", "minatar": "MinAtar/SpaceInvaders-v1"}
        env_id = suite_game.get(env, env.replace("MinAtar-", "MinAtar/"))
        assert preset_path(algo, env_id) == Path(str(path)), path.name
        cfg = make_config(algo, env_id)  # raises on an unknown field or a bad value
        assert cfg.algo == algo and cfg.env_id == env_id


def test_a_preset_with_a_base_overrides_only_what_it_names(tmp_path: Path) -> None:
    """``base = "FILE"`` starts from that preset and this file's fields win; a missing base, a
    non-string one and a chain that loops are one-line errors naming the file."""
    from ascent.config import load_preset

    (tmp_path / "parent.toml").write_text('lr = 0.001\nent_coef = 0.03\n[env_kwargs]\nsize = 3\n')
    (tmp_path / "child.toml").write_text('base = "parent.toml"\nent_coef = 0.01\n')
    assert load_preset(tmp_path / "child.toml") == {"lr": 0.001, "ent_coef": 0.01, "env_kwargs": {"size": 3}}
    (tmp_path / "grandchild.toml").write_text('source = "a note"\nbase = "child.toml"\nlr = 0.0003\n')
    assert load_preset(tmp_path / "grandchild.toml") == {"lr": 0.0003, "ent_coef": 0.01, "env_kwargs": {"size": 3}}
    (tmp_path / "orphan.toml").write_text('base = "gone.toml"\n')
    with pytest.raises(AscentError, match="gone.toml not found"):
        load_preset(tmp_path / "orphan.toml")
    (tmp_path / "number.toml").write_text("base = 3\n")
    with pytest.raises(AscentError, match="must be a file name"):
        load_preset(tmp_path / "number.toml")
    (tmp_path / "a.toml").write_text('base = "b.toml"\n')
    (tmp_path / "b.toml").write_text('base = "a.toml"\n')
    with pytest.raises(AscentError, match="comes back to itself"):
        load_preset(tmp_path / "a.toml")
    result = subprocess.run([ascent_bin(), "train", "ppo", "CartPole-v1", "--preset", str(tmp_path / "a.toml"),
                             "--out", str(tmp_path / "run")], capture_output=True, text=True)
    assert result.returncode != 0 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert "comes back to itself" in result.stderr and not (tmp_path / "run").exists()


def test_a_presets_env_kwargs_reach_the_env() -> None:
    """Ant-v5's presets, every algorithm's, leave the contact forces out of the observation
    (v4's 27 values, what the published Ant figures trained on): the preset's [env_kwargs] table,
    merged with its base preset's fields in A2C's and REINFORCE's, is what gym.make gets."""
    pytest.importorskip("mujoco")
    from ascent.config import make_config
    from ascent.envs import make_env

    for algo in ("ppo", "trpo", "a2c", "reinforce"):
        cfg = make_config(algo, "Ant-v5")
        assert cfg.env_kwargs == {"include_cfrc_ext_in_observation": False}
        env = make_env("Ant-v5", 1, env_kwargs=cfg.env_kwargs)
        assert env.obs_dim == 27
        env.close()
    default = make_env("Ant-v5", 1)
    assert default.obs_dim == 105
    default.close()


_HELPER_SCRIPT = """
import os, signal, sys
import ascent, ascent.plots as plots
out = sys.argv[1]
FAST = {"num_envs": 2, "num_steps": 128, "minibatch_size": 128, "epochs": 1}
def run(name):
    ascent.train("ppo", "CartPole-v1", steps=256, out=f"{out}/{name}", overrides=FAST, progress=False, preset=None)
    return plots._helper
run("a"); first = run("b")
print(first.requests, first.proc.pid)
first.proc.send_signal(signal.SIGKILL); first.proc.wait()
second = run("c")  # the dead helper is replaced, and the figure still drawn
print(second.requests, second.proc.pid)
pid = os.fork()
if pid == 0:  # a forked child draws through a helper of its own, never through its parent's pipe
    child = run("d")
    os._exit(0 if child is not second and child.owner == os.getpid() else 3)
print(os.waitpid(pid, 0)[1])
"""


def test_one_drawing_helper_serves_a_processs_runs_in_turn(tmp_path: Path) -> None:
    """A sweep's or a tuning's trials draw their curves through one helper process, which imports
    matplotlib once; a helper that died is replaced, and a forked child never shares its parent's."""
    p = subprocess.run([sys.executable, "-c", _HELPER_SCRIPT, str(tmp_path)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    (served, first_pid), (served_after, second_pid), (child_status,) = (
        line.split() for line in p.stdout.splitlines())
    assert served == "2" and served_after == "1" and first_pid != second_pid and child_status == "0"
    for name in "abcd":
        assert (tmp_path / name / "curves.png").stat().st_size > 10_000


def test_the_update_runs_on_update_threads_and_collection_on_torch_threads(tmp_path: Path, monkeypatch) -> None:
    """update_threads sets torch's threads for the update only (the envs wait then); 0 keeps
    torch_threads, -1 takes every core the run may use: a pool's share where one set it."""
    import torch

    import ascent.algos.ppo as ppo
    from ascent.envs.gym_adapter import cpu_cores
    from ascent.train import share_cores, update_threads

    seen: dict[str, set[int]] = {"update": set(), "collect": set()}
    real_update = ppo.update

    def update(*args, **kwargs):  # the real update, watched
        seen["update"].add(torch.get_num_threads())
        return real_update(*args, **kwargs)

    monkeypatch.setattr(ppo, "update", update)
    ascent.train("ppo", "CartPole-v1", steps=512, out=tmp_path / "r", progress=False, preset=None, curves=False,
                 overrides={**FAST, "update_threads": 2},
                 on_update=lambda event: seen["collect"].add(torch.get_num_threads()))
    assert seen == {"update": {2}, "collect": {1}}

    cfg = ascent.make_config("ppo", "CartPole-v1", overrides={"torch_threads": 3})
    assert update_threads(cfg) == 3
    every = ascent.make_config("ppo", "CartPole-v1", overrides={"update_threads": -1})
    assert update_threads(every) == cpu_cores()
    share_cores(1)
    try:
        assert update_threads(every) == 1
    finally:
        share_cores(None)
    with pytest.raises(AscentError, match="update_threads=-2"):
        ascent.make_config("ppo", "CartPole-v1", overrides={"update_threads": -2})


def test_the_summary_counts_in_words_and_the_log_says_each_line_once(tmp_path: Path, capsys) -> None:
    run = ascent.train("ppo", "CartPole-v1", seed=0, steps=256, out=tmp_path / "one", target=None,
                       overrides={"num_envs": 1, "num_steps": 256, "minibatch_size": 64, "epochs": 1})
    assert run.updates == 1 and ", 1 update in " in str(run), str(run)
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("[")]
    assert lines and len(lines) == len(set(lines)), lines  # the forced final line is not a repeat


def test_the_smoke_test_cap_cuts_budgets_and_the_evaluation_cadence(monkeypatch: pytest.MonkeyPatch) -> None:
    from ascent.config import fresh_config

    monkeypatch.setenv("ASCENT_MAX_STEPS", "1000")
    cfg = fresh_config("ppo", "CartPole-v1", steps=50_000, overrides={"eval_every": 10_000})
    assert (cfg.total_steps, cfg.eval_every) == (1000, 1000)  # so the capped run still evaluates once
    assert fresh_config("ppo", "CartPole-v1", steps=50_000).eval_every == 0  # off stays off
    assert fresh_config("ppo", "CartPole-v1", overrides={"eval_every": 500}).eval_every == 500

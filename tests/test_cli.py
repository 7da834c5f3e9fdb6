"""The command line, end to end, in real subprocesses."""

import json
import subprocess

import pytest
from conftest import ascent_bin


def run(args, env, **kw):
    return subprocess.run([ascent_bin(), *args], capture_output=True, text=True, env=env, timeout=300, **kw)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, request):
    import os

    from conftest import ROOT

    env = dict(os.environ, PYTHONPATH=str(ROOT / "tests"))
    out = tmp_path_factory.mktemp("cli") / "run"
    p = run(["train", "reinforce", "CartPole-v1", "--episodes", "40", "--seed", "1", "--out", str(out)], env)
    assert p.returncode == 0, p.stderr
    return out, env, p


def test_train_writes_the_run_directory(trained):
    out, _, p = trained
    for name in ("config.toml", "episodes.csv", "updates.csv", "model.safetensors", "model.json", "curves.png",
                 "checkpoint.safetensors", "run.json"):
        assert (out / name).is_file(), name
    header = (out / "episodes.csv").read_text().splitlines()
    assert header[0] == "step,episode,return,length,time" and len(header) == 41
    assert "loss/policy" in (out / "updates.csv").read_text().splitlines()[0]
    assert str(out) in p.stdout
    versions = json.loads((out / "run.json").read_text())["versions"]
    assert {"ascent", "torch", "gymnasium", "numpy", "device"} <= set(versions)


def test_eval_json(trained):
    out, env, _ = trained
    p = run(["eval", str(out), "--episodes", "5", "--json"], env)
    assert p.returncode == 0, p.stderr
    report = json.loads(p.stdout)
    assert report["episodes"] == 5 and len(report["returns"]) == 5
    assert {"mean_return", "std_return"} <= set(report)
    p = run(["eval", str(out), "--episodes", "3", "--deterministic"], env)
    assert p.returncode == 0 and "deterministic" in p.stdout


def test_plot_overlays_runs(trained, tmp_path):
    out, env, _ = trained
    target = tmp_path / "both.png"
    p = run(["plot", str(out), str(out), "-o", str(target)], env)
    assert p.returncode == 0, p.stderr
    assert target.stat().st_size > 10_000


def test_config_rerun_is_exact(trained, tmp_path):
    out, env, _ = trained
    p = run(["train", "reinforce", "CartPole-v1", "--config", str(out / "config.toml"), "--out", str(tmp_path / "again"),
             "--quiet"], env)
    assert p.returncode == 0, p.stderr
    cols = lambda f: [line.split(",")[:4] for line in f.read_text().splitlines()]  # noqa: E731
    assert cols(out / "episodes.csv") == cols(tmp_path / "again" / "episodes.csv")


def test_user_env_module_form(tmp_path, cli_env):
    p = run(["train", "ppo", "user_envs:Corridor-v0", "--steps", "4096", "--out", str(tmp_path / "c"), "--quiet",
             "--set", "num_envs=4", "--set", "num_steps=64"], cli_env)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "c" / "model.safetensors").exists()


BAD = [
    (["train", "dqn", "CartPole-v1"], "unknown algorithm 'dqn'"),
    (["train", "ppo", "CartPol-v1"], "did you mean: CartPole-v1"),
    (["train", "ppo", "CartPole-v1", "--set", "gama=0.9"], "did you mean: gamma"),
    (["train", "ppo", "CartPole-v1", "--set", "gamma=1.5"], "gamma=1.5 must be in [0, 1]"),
    (["train", "ppo", "CartPole-v1", "--set", "lr=-1"], "lr=-1.0 must be a positive number"),
    (["train", "ppo", "CartPole-v1", "--set", "lr=fast"], "bad value for lr"),
    (["train", "ppo", "CartPole-v1", "--set", "minibatch_size=100"], "does not divide into minibatch_size=100"),
    (["train", "ppo", "CartPole-v1", "--set", "nonsense"], "--set expects key=value"),
    (["train", "ppo", "CartPole-v1", "--set", "num_envs=2.5"], "is not an integer"),
    (["train", "ppo", "CartPole-v1", "--set", "hidden_sizes=wide"], "bad value for hidden_sizes"),
    (["train", "ppo", "CartPole-v1", "--device", "cuda"], "CUDA is not available"),
    (["train", "ppo", "user_envs:TextObs-v0"], "unsupported observation space"),
    (["train", "ppo", "user_envs:DictAction-v0"], "unsupported action space"),
    (["train", "ppo", "ascent/PixelCue-v0", "--set", "normalize_obs=true"], "set normalize_obs=false"),
    (["train", "ppo", "nomodule:Thing-v0"], "cannot import the module"),
    (["train", "ppo"], "train needs ALGO and ENV_ID"),
    (["train", "ppo", "CartPole-v1", "--steps", "abc"], "invalid int value"),
    (["train", "--resume", "/nonexistent/run"], "cannot resume"),
    (["eval", "/nonexistent/run"], "no run directory or model at"),
    (["plot", "/nonexistent/run"], "has no episodes.csv"),
    (["frobnicate"], "invalid choice"),
    (["config", "sac"], "unknown algorithm"),
    (["config", "ppo", "--text"], "unknown text estimator 'ppo'"),
    (["eval", "/nonexistent/run", "--deterministic", "--stochastic"], "give one"),
    (["eval", "/nonexistent/run", "--json", "--video", "v"], "--json prints"),
    (["diagnose", "/nonexistent/run", "--steps", "100"], "--steps: not for the RUN_DIR form"),
    (["diagnose", "text:addition", "--episodes", "4"], "--episodes: not for the text:TASK form"),
]


@pytest.mark.parametrize("args, needle", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_is_one_clean_line(args, needle, cli_env, tmp_path):
    if args[0] == "train" and "--resume" not in args:
        args = [*args, "--out", str(tmp_path / "never")]
    p = run(args, cli_env)
    assert p.returncode == 2, (p.returncode, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), p.stderr
    assert needle in lines[0], lines[0]
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "never").exists()  # nothing written


def test_non_empty_run_dir_is_never_overwritten(trained, cli_env):
    out, _, _ = trained
    before = (out / "episodes.csv").read_bytes()
    p = run(["train", "reinforce", "CartPole-v1", "--episodes", "5", "--out", str(out)], cli_env)
    assert p.returncode == 2 and "--resume" in p.stderr and "--force" in p.stderr
    assert (out / "episodes.csv").read_bytes() == before


def test_config_lists_the_text_estimators_fields_and_a_closed_pipe_is_no_error(cli_env):
    p = run(["config", "grpo"], cli_env)
    assert p.returncode == 0 and "grpo text config fields" in p.stdout, p.stderr
    rows = [line.split() for line in p.stdout.splitlines()[1:]]
    assert ["clip", "0.2"] == rows[[r[0] for r in rows].index("clip")][:2]  # GRPO's own default, not the field's 0
    assert all(len(r) > 2 for r in rows), "every field says what it is"
    p = run(["config", "reinforce"], cli_env)
    assert "reinforce config fields" in p.stdout and "ascent config reinforce --text" in p.stdout
    assert "reinforce text config fields" in run(["config", "reinforce", "--text"], cli_env).stdout
    # a reader that has left before the output comes (as ascent config ppo | head -1 does after its
    # line): the exit a pipe's writer gets, and no error line (the real script: the test shim relays)
    from conftest import real_ascent_bin

    shell = subprocess.run(f"{real_ascent_bin()} config ppo | true; echo ${{PIPESTATUS[0]}}", shell=True,
                           executable="/bin/bash", capture_output=True, text=True, env=cli_env, timeout=120)
    assert shell.stdout.strip() in ("0", "141") and shell.stderr == "", shell.stderr


def test_help_lists_commands(cli_env):
    p = run(["--help"], cli_env)
    assert all(c in p.stdout for c in ("train", "eval", "plot", "config"))
    p = run(["train", "--help"], cli_env)
    assert all(o in p.stdout for o in ("--seed", "--steps", "--episodes", "--target", "--set", "--device", "--resume"))


def test_the_package_and_the_cli_load_without_torch_until_a_command_needs_it(cli_env):
    """`import ascent`, `ascent --help` and mistyped arguments or settings answer at once (no torch); the
    public names load on first use."""
    import sys

    probe = ("import sys, ascent, ascent.cli\n"
             "assert 'torch' not in sys.modules, 'import ascent pulled in torch'\n"
             "import gymnasium\n"
             "assert 'ascent/PixelCue-v0' in gymnasium.registry, 'import ascent registers its own envs'\n"
             "assert ascent.cli.main(['train', 'ppo', 'CartPole-v1', '--steps', 'abc']) == 2\n"
             "assert ascent.cli.main(['train', 'ppo', 'CartPole-v1', '--set', 'lr=fast']) == 2\n"
             "assert ascent.cli.main(['train', 'ppo', 'CartPole-v1', '--set', 'minibatch_size=100']) == 2\n"
             "assert ascent.cli.main(['config', 'ppo']) == 0\n"
             "assert 'torch' not in sys.modules, 'a command that needs no model pulled in torch'\n"
             "from ascent import train, PPOConfig\n"
             "assert train is ascent.train and callable(train) and 'torch' in sys.modules\n"
             "assert {'train', 'load', 'evaluate', 'Agent', 'AscentError'} <= set(dir(ascent))\n"
             "try:\n"
             "    ascent.trian\n"
             "except AttributeError as e:\n"
             "    assert 'trian' in str(e)\n"
             "else:\n"
             "    raise AssertionError('a misspelt name resolved')\n")
    p = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=cli_env, timeout=120)
    assert p.returncode == 0, p.stderr
    # the submodules ascent/train.py and ascent/evaluate.py, imported first, leave the functions in place
    probe = ("import types, ascent.multiseed, ascent.evaluate, ascent\n"
             "assert isinstance(ascent.train, types.FunctionType), ascent.train\n"
             "assert isinstance(ascent.evaluate, types.FunctionType), ascent.evaluate\n")
    p = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=cli_env, timeout=120)
    assert p.returncode == 0, p.stderr


def test_python_dash_m_ascent_is_the_same_command(cli_env):
    import sys

    p = subprocess.run([sys.executable, "-m", "ascent", "train", "ppo", "CartPole-v1", "--set", "lr=fast"],
                       capture_output=True, text=True, env=cli_env, timeout=120)
    assert p.returncode == 2 and p.stderr.startswith("error: bad value for lr"), p.stderr
    p = subprocess.run([sys.executable, "-m", "ascent", "--version"], capture_output=True, text=True, env=cli_env,
                       timeout=120)
    assert p.returncode == 0 and p.stdout.startswith("ascent "), (p.stdout, p.stderr)


def test_a_new_runs_config_is_built_in_one_place(tmp_path):
    """fresh_config, which train() and the CLI's early check both call: file, then overrides, then arguments."""
    import math

    from ascent.config import fresh_config, to_toml
    from ascent.errors import AscentError

    cfg = fresh_config("reinforce", "CartPole-v1", steps=1000, target="none")
    assert (cfg.total_steps, cfg.total_episodes, cfg.target_return) == (1000, 0, math.inf)  # --steps alone: steps
    saved = tmp_path / "config.toml"
    saved.write_text(to_toml(fresh_config("ppo", "CartPole-v1", overrides={"lr": 0.001}, seed=3), ""))
    again = fresh_config("ppo", "CartPole-v1", config=saved, overrides={"ent_coef": 0.02}, seed=4, target=400)
    assert (again.lr, again.ent_coef, again.seed, again.target_return) == (0.001, 0.02, 4, 400.0)
    with pytest.raises(AscentError, match="for another algorithm"):
        fresh_config("a2c", "CartPole-v1", config=saved)
    with pytest.raises(AscentError, match="target='soon'"):
        fresh_config("ppo", "CartPole-v1", target="soon")

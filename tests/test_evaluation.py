"""Evaluation during training (``eval_every``): evaluations.csv holds what ``ascent eval`` would
say of the policy at those steps, the run trains exactly what it trains without them, and a
resumed run makes the evaluations after its checkpoint again."""

from __future__ import annotations

import csv
from pathlib import Path

import gymnasium as gym
import pytest
import torch
from safetensors.torch import load_file

import ascent
from ascent.errors import AscentError

SHORT = {"env_backend": "gymnasium", "num_envs": 4, "num_steps": 128, "minibatch_size": 128, "epochs": 2}


def _rows(path, drop: tuple[str, ...] = ("time",)) -> list[dict[str, str]]:
    with open(path) as f:
        return [{k: v for k, v in row.items() if k not in drop} for row in csv.DictReader(f)]


def test_evaluations_are_the_policys_at_those_steps_and_leave_training_as_it_was(tmp_path) -> None:
    events = []
    run = ascent.train("ppo", "CartPole-v1", seed=1, steps=6000, target=None, out=tmp_path / "det", progress=False,
                       overrides={**SHORT, "eval_every": 2000, "eval_episodes": 4},
                       on_update=lambda e: events.append((e.steps, e.evaluation)))
    rows = _rows(tmp_path / "det" / "evaluations.csv")
    # one row at the first update past each multiple of 2,000 steps (512 steps per update)
    assert [int(r["step"]) for r in rows] == [2048, 4096, 6144] and run.steps == 6144
    assert [(s, e) for s, e in events if e is not None] == [(int(r["step"]), float(r["mean_return"])) for r in rows]
    assert all(e is None for s, e in events if s not in (2048, 4096, 6144))
    final = ascent.evaluate(tmp_path / "det", episodes=4, deterministic=True)
    assert float(rows[-1]["mean_return"]) == final["mean_return"] and int(rows[-1]["episodes"]) == 4

    # sampled evaluation actions come from the training RNG's own generator, set aside: the
    # episodes and updates are those of the same run without evaluations
    ascent.train("ppo", "CartPole-v1", seed=1, steps=6000, target=None, out=tmp_path / "sto", progress=False,
                 overrides={**SHORT, "eval_every": 1000, "eval_episodes": 3, "eval_deterministic": False})
    ascent.train("ppo", "CartPole-v1", seed=1, steps=6000, target=None, out=tmp_path / "none", progress=False,
                 overrides=SHORT)
    assert not (tmp_path / "none" / "evaluations.csv").exists()
    assert _rows(tmp_path / "sto" / "episodes.csv") == _rows(tmp_path / "none" / "episodes.csv")
    timing = ("time", "train/steps_per_second")
    assert _rows(tmp_path / "sto" / "updates.csv", timing) == _rows(tmp_path / "none" / "updates.csv", timing)


def test_a_resumed_run_drops_the_evaluations_after_its_checkpoint_and_makes_them_again(tmp_path) -> None:
    values = {**SHORT, "eval_every": 1024, "eval_episodes": 2}
    ascent.train("ppo", "CartPole-v1", seed=2, steps=4096, target=None, out=tmp_path / "whole", progress=False,
                 overrides=values)
    ascent.train("ppo", "CartPole-v1", seed=2, steps=4096, target=None, out=tmp_path / "cut", progress=False,
                 overrides=values, stop_at_steps=2048)
    with open(tmp_path / "cut" / "evaluations.csv", "a") as f:  # as if killed after an evaluation the checkpoint missed
        f.write("3072,6,0.5,123.0,0.0,2\n")
    ascent.train("ppo", resume=tmp_path / "cut", progress=False)
    assert _rows(tmp_path / "cut" / "evaluations.csv") == _rows(tmp_path / "whole" / "evaluations.csv")
    assert [int(r["step"]) for r in _rows(tmp_path / "whole" / "evaluations.csv")] == [1024, 2048, 3072, 4096]


def test_best_model_is_the_policy_of_the_best_evaluation_and_survives_a_resume(tmp_path, capsys) -> None:
    from ascent.cli import main

    values = {**SHORT, "eval_every": 1024, "eval_episodes": 3}
    main(["train", "ppo", "CartPole-v1", "--seed", "4", "--steps", "8192", "--target", "none", "--quiet",
          "--out", str(tmp_path / "whole"), *[a for k, v in values.items() for a in ("--set", f"{k}={v}")]])
    rows = _rows(tmp_path / "whole" / "evaluations.csv")
    means = [float(r["mean_return"]) for r in rows]
    best = rows[means.index(max(means))]  # the first of equal bests: a later tie does not replace it
    assert best is not rows[-1]  # this seed's best comes before the end, so best_model is not model
    best_model = tmp_path / "whole" / "best_model"
    assert f"best evaluation: {max(means):.1f} at step {int(best['step']):,}" in capsys.readouterr().out
    chosen = ascent.evaluate(best_model, episodes=3, deterministic=True)  # the seeds evaluations use
    assert chosen["mean_return"] == max(means)
    assert ascent.load(best_model).algo == "ppo"

    ascent.train("ppo", "CartPole-v1", seed=4, steps=8192, target=None, out=tmp_path / "cut", progress=False,
                 overrides=values, stop_at_steps=4096)
    ascent.train("ppo", resume=tmp_path / "cut", progress=False)
    whole, cut = load_file(f"{best_model}.safetensors"), load_file(tmp_path / "cut" / "best_model.safetensors")
    assert whole.keys() == cut.keys() and all(torch.equal(whole[k], cut[k]) for k in whole)


def test_eval_every_with_an_env_factory_is_one_clear_error(tmp_path) -> None:
    with pytest.raises(AscentError, match="register the factory"):
        ascent.train("ppo", env=lambda: gym.make("CartPole-v1"), steps=1000, out=tmp_path / "f", progress=False,
                     overrides={"eval_every": 500})
    assert not (tmp_path / "f").exists()
    with pytest.raises(AscentError, match="eval_episodes=0"):
        ascent.train("ppo", "CartPole-v1", steps=1000, out=tmp_path / "g", progress=False,
                     overrides={"eval_every": 500, "eval_episodes": 0})


def test_force_clears_an_evaluated_run_as_one_of_its_own(tmp_path) -> None:
    """evaluations.csv is a run file: ``force`` starts the run afresh over it (a file ascent did
    not write would make it refuse), and the new run's evaluations replace the old ones."""
    values = {**SHORT, "eval_every": 1024, "eval_episodes": 2}
    ascent.train("ppo", "CartPole-v1", seed=3, steps=2048, target=None, out=tmp_path / "r", progress=False,
                 overrides=values)
    ascent.train("ppo", "CartPole-v1", seed=3, steps=1024, target=None, out=tmp_path / "r", progress=False,
                 overrides=values, force=True)
    assert [int(r["step"]) for r in _rows(tmp_path / "r" / "evaluations.csv")] == [1024]
    best = ascent.load(tmp_path / "r" / "best_model")  # the new run's, not the old one's
    assert best.policy is not None and '"step": 1024' in (tmp_path / "r" / "best_model.json").read_text()


def test_preset_none_is_accepted_as_a_word_and_evaluating_no_episodes_is_one_line(tmp_path) -> None:
    run = ascent.train("ppo", "CartPole-v1", steps=256, preset="none", out=tmp_path / "r", progress=False)
    assert run.config.num_envs == ascent.make_config("ppo", "CartPole-v1", preset=None).num_envs
    for episodes in (0, -1):
        with pytest.raises(ascent.AscentError, match="at least 1 episode"):
            ascent.evaluate(run.run_dir, episodes=episodes)


def test_the_curves_show_the_evaluations_over_the_training_average(tmp_path) -> None:
    import numpy as np

    from ascent.plots import plot_runs

    ascent.train("ppo", "CartPole-v1", seed=5, steps=4096, target=None, out=tmp_path / "r", progress=False,
                 overrides={**SHORT, "eval_every": 1024, "eval_episodes": 2})
    rows = _rows(tmp_path / "r" / "evaluations.csv")
    episode_steps = [int(r["step"]) for r in _rows(tmp_path / "r" / "episodes.csv")]
    for x in ("steps", "episodes"):
        average_panel = plot_runs([tmp_path / "r"], x=x).axes[1]
        marked = [line for line in average_panel.get_lines() if line.get_marker() == "o"]
        assert len(marked) == 1
        np.testing.assert_array_equal(marked[0].get_ydata(), [float(r["mean_return"]) for r in rows])
        # against episodes: each evaluation sits at the count of episodes finished by its step
        want = [int(r["step"]) if x == "steps" else sum(s <= int(r["step"]) for s in episode_steps) for r in rows]
        np.testing.assert_array_equal(marked[0].get_xdata(), want)
    plain = ascent.train("ppo", "CartPole-v1", steps=512, out=tmp_path / "p", progress=False, overrides=SHORT)
    assert not [line for line in plot_runs([plain.run_dir]).axes[1].get_lines() if line.get_marker() == "o"]


def test_a_sampled_evaluation_is_the_same_in_any_random_state_and_leaves_it_alone(tmp_path) -> None:
    run = ascent.train("ppo", "CartPole-v1", seed=6, steps=2048, target=None, out=tmp_path / "r", progress=False,
                       overrides=SHORT)
    first = ascent.evaluate(run.run_dir, episodes=6, deterministic=False)["returns"]
    agent = ascent.load(run.run_dir)
    torch.manual_seed(12345)
    torch.rand(100)  # the process's random state moves on
    state = torch.get_rng_state()
    assert ascent.evaluate(agent, episodes=6, deterministic=False)["returns"] == first
    assert torch.equal(torch.get_rng_state(), state)  # and is as the evaluation found it
    other = ascent.evaluate(agent, episodes=6, deterministic=False, seed=1)["returns"]
    assert other != first  # another seed, other episodes
    pytest.importorskip("moviepy")
    from ascent.evaluate import record_video

    # a sampled recording too: the same video from any random state, which it leaves alone
    (video,) = record_video(agent, str(tmp_path / "a"), deterministic=False)
    torch.rand(100)
    state = torch.get_rng_state()
    (again,) = record_video(agent, str(tmp_path / "b"), deterministic=False)
    assert torch.equal(torch.get_rng_state(), state)
    assert Path(video).read_bytes() == Path(again).read_bytes()

"""Many malformed configs and arguments: each must be one clean AscentError, never a traceback."""

import random

import pytest

from ascent.cli import main
from ascent.config import CONFIGS, make_config
from ascent.errors import AscentError

BAD_VALUES = ["-1", "0", "nan", "inf", "1e99", "abc", "[1, 2", "true", "''", "[]", "[0]", "1.5", "-0.5", "None",
              '"x"', "[1.5, 2]", "{a=1}", "1e-400"]


def test_every_field_with_every_bad_value_is_clean():
    rng = random.Random(0)
    checked = 0
    for algo, cls in CONFIGS.items():
        for field in cls.__dataclass_fields__:
            if field in ("env_id",) or (algo == "reinforce" and field == "num_envs"):
                continue
            for value in rng.sample(BAD_VALUES, 8):
                try:
                    make_config(algo, "CartPole-v1", {field: value}, preset=None)
                except AscentError as e:
                    assert "\n" not in str(e) and field.split("_")[0] in str(e), (field, value, str(e))
                    checked += 1
                # A value that is valid for this field (e.g. "1.5" for lr) may pass; anything else
                # (TypeError, ValueError, ...) escaping here fails the test.
    assert checked > 200


@pytest.mark.parametrize("seed", range(40))
def test_random_cli_arguments_give_clean_exit(seed, capsys, tmp_path):
    rng = random.Random(seed)
    words = ["train", "eval", "plot", "config", "ppo", "a2c", "reinforce", "trpo", "dqn", "CartPole-v1", "Nope-v0",
             "--steps", "--episodes", "--seed", "-5", "x", "--set", "lr=0", "gamma=2", "--device", "gpu",
             "--resume", str(tmp_path), "--target", "--json", "--out", "--preset", "missing.toml", "num_envs=0"]
    argv = [rng.choice(words) for _ in range(rng.randint(1, 6))]
    if "--out" in argv or argv[:1] == ["train"]:
        argv += ["--steps", "0", "--out", str(tmp_path / "o")]  # never a real training run
    code = main(argv)
    err = capsys.readouterr().err
    assert code in (0, 2), (argv, code)
    if code == 2 and err:
        assert err.startswith("error: ") and len(err.strip().splitlines()) == 1, (argv, err)

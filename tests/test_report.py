"""Run statistics against brute-force references."""

import numpy as np

from ascent.report import iqm, probability_of_improvement, report, stratified_bootstrap_ci


def test_iqm_is_the_25_percent_trimmed_mean():
    x = np.array([9.0, 1, 2, 3, 100, 4, 5, -50])
    assert iqm(x) == np.mean([2, 3, 4, 5])
    assert iqm(np.arange(4.0)) == 1.5


def test_probability_of_improvement_brute_force():
    rng = np.random.default_rng(0)
    x, y = rng.integers(0, 5, 7).astype(float), rng.integers(0, 5, 9).astype(float)
    ref = sum((a > b) + 0.5 * (a == b) for a in x for b in y) / (len(x) * len(y))
    assert np.isclose(probability_of_improvement(x, y), ref)
    assert probability_of_improvement(np.ones(3) * 2, np.ones(3)) == 1.0


def test_stratified_bootstrap_ci_covers_and_shrinks():
    rng = np.random.default_rng(1)
    small = [rng.normal(10, 2, 10)]
    large = [rng.normal(10, 2, 400)]
    p1, lo1, hi1 = stratified_bootstrap_ci(small, iqm, reps=500)
    p2, lo2, hi2 = stratified_bootstrap_ci(large, iqm, reps=500)
    assert lo1 <= p1 <= hi1 and lo2 <= p2 <= hi2
    assert lo2 < 10 < hi2
    assert (hi2 - lo2) < (hi1 - lo1) / 3
    # Resampling stays within each stratum: two strata at 0 and 100 always keep their sizes.
    p, lo, hi = stratified_bootstrap_ci([np.zeros(3), np.full(3, 100.0)], np.mean, reps=200)
    assert p == lo == hi == 50.0


def test_report_on_evaluations_judges_each_run_by_its_last_evaluation(tmp_path):
    import csv

    import pytest

    import ascent
    from ascent.cli import main
    from ascent.errors import AscentError

    sets = {"env_backend": "gymnasium", "num_envs": 4, "num_steps": 128, "minibatch_size": 128, "epochs": 2,
            "eval_every": 1024, "eval_episodes": 2}
    last = {}
    for group, lr in (("slow", 1e-4), ("fast", 1e-3)):
        for seed in (0, 1):
            run = tmp_path / group / f"s{seed}"
            ascent.train("ppo", "CartPole-v1", seed=seed, steps=4096, target=None, out=run, progress=False,
                         overrides={**sets, "lr": lr})
            with open(run / "evaluations.csv") as f:
                last[run] = float(list(csv.DictReader(f))[-1]["mean_return"])
    assert main(["report", str(tmp_path / "slow"), str(tmp_path / "fast"), "--metric", "eval",
                 "-o", str(tmp_path / "rep")]) == 0
    text = (tmp_path / "rep" / "report.md").read_text()
    assert "IQM final evaluation return" in text
    with open(tmp_path / "rep" / "report.csv") as f:
        rows = {r["group"]: r for r in csv.DictReader(f)}
    for group in ("slow", "fast"):  # two runs: their IQM and mean are the mean of their last evaluations
        want = np.mean([v for k, v in last.items() if k.parent.name == group])
        assert float(rows[group]["mean"]) == pytest.approx(want) and float(rows[group]["iqm"]) == pytest.approx(want)
    assert (tmp_path / "rep" / "report.png").exists()

    ascent.train("ppo", "CartPole-v1", steps=512, out=tmp_path / "plain", progress=False,
                 overrides={k: v for k, v in sets.items() if not k.startswith("eval")})
    with pytest.raises(AscentError, match="has no evaluations; train with --set eval_every=N"):
        report([tmp_path / "plain"], metric="eval")

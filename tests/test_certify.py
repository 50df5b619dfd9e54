"""Certified robustness by median smoothing (docs/CERTIFIED.md): the bound formulas against hand
computations, their growth with the radius, their coverage on a function whose worst case is known,
the soundness check against an attack on a real (smoke) model, and ``bench certify`` end to end."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pandas as pd
import pytest
import torch

from trajrobust import certbounds as CB
from trajrobust.certbounds import (binom_quantile, box_metric_bounds, clamped_mean_bounds, median_bounds,
                                   norm_cdf, order_indices)
from trajrobust.certify import CertifySettings

# ---------------------------------------------------------------------------------------------
# The statistics, by hand


def test_order_statistics_match_a_hand_computed_case():
    # r = 0: p_lo = p_hi = 1/2. Binomial(10, 1/2): P(<= 1) = 11/1024 < 0.05 <= P(<= 2) = 56/1024, so
    # l = 2; P(<= 7) = 968/1024 < 0.95 <= P(<= 8) = 1013/1024, so u = 8 + 1 = 9
    assert order_indices(10, 0.0, 1.0, 0.05) == (2, 9)
    lo, hi = median_bounds(np.arange(1.0, 11.0)[::-1].copy(), 0.0, 1.0, 0.05)  # order of the samples is irrelevant
    assert (float(lo), float(hi)) == (2.0, 9.0)
    # r / sigma = Phi^-1(3/4): p_lo = 1/4, p_hi = 3/4. Binomial(20, 1/4): P(<= 2) = 0.0913 < 0.1 <= P(<= 3)
    # = 0.2252 -> l = 3; Binomial(20, 3/4): P(<= 16) = 0.7748 < 0.9 <= P(<= 17) = 0.9087 -> u = 18
    r = float(CB.norm_ppf(0.75))
    assert order_indices(20, r, 1.0, 0.1) == (3, 18)
    assert order_indices(20, 2 * r, 2.0, 0.1) == (3, 18)  # only r / sigma matters
    # a radius too large for N: no finite bound (Binomial(20, Phi(-4)) = 0 with probability 0.9994)
    assert order_indices(20, 4.0, 1.0, 0.1) == (0, 21)
    lo, hi = median_bounds(np.arange(20.0), 4.0, 1.0, 0.1)
    assert np.isneginf(lo) and np.isposinf(hi)


def test_the_numpy_fallbacks_agree_with_scipy(monkeypatch):
    scipy_stats = pytest.importorskip("scipy.stats")
    cases = [(1e-3, 512, 0.0228), (0.999, 512, 0.977), (0.05, 10, 0.5), (8.3e-6, 1024, 0.159), (0.5, 7, 0.0)]
    want = [int(scipy_stats.binom.ppf(q, n, p)) for q, n, p in cases]
    ppf = [float(scipy_stats.norm.ppf(p)) for p in (0.01, 0.3, 0.5, 0.99)]
    monkeypatch.setattr(CB, "_stats", None)
    assert [binom_quantile(q, n, p) for q, n, p in cases] == want
    assert np.allclose([float(CB.norm_ppf(p)) for p in (0.01, 0.3, 0.5, 0.99)], ppf, atol=1e-9)
    assert float(norm_cdf(1.0)) == pytest.approx(0.841344746, abs=1e-9)


def test_box_bounds_of_the_metrics_by_hand_and_by_brute_force():
    fut = np.zeros((1, 1, 2))
    lo, hi = np.array([[[-1.0, -2.0]]]), np.array([[[3.0, 1.0]]])
    u, n = np.array([[[1.0, 0.0]]]), np.array([[[0.0, -1.0]]])  # heading +x, right normal -y
    m = box_metric_bounds(lo, hi, fut, u, n, np.array([True]))
    assert m["ade_upper"][0] == pytest.approx(math.sqrt(13)) and m["ade_lower"][0] == 0.0
    assert (m["lateral_lower"][0], m["lateral_upper"][0]) == (-1.0, 2.0)  # lateral = -p_y
    assert (m["longitudinal_lower"][0], m["longitudinal_upper"][0]) == (-1.0, 3.0)
    # random boxes, truths and directions: no point of the box leaves the bounds, and a corner attains them
    from trajrobust.metrics import Truth, lateral, longitudinal

    rng = np.random.default_rng(0)
    b, t = 5, 4
    fut = rng.normal(0, 3, (b, t, 2))
    lo = fut + rng.normal(0, 2, (b, t, 2))
    hi = lo + rng.uniform(0, 3, (b, t, 2))
    ang = rng.uniform(-np.pi, np.pi, (b, t))
    u = np.stack([np.cos(ang), np.sin(ang)], -1)
    n = np.stack([u[..., 1], -u[..., 0]], -1)
    m = box_metric_bounds(lo, hi, fut, u, n, np.ones(b, bool))
    truth = Truth(torch.tensor(fut), torch.tensor(u), torch.tensor(n), torch.ones(b, dtype=torch.bool))
    corners = [np.where(np.array(c).reshape(1, 1, 2), hi, lo) for c in ((0, 0), (0, 1), (1, 0), (1, 1))]
    pts = [lo + rng.uniform(0, 1, lo.shape) * (hi - lo) for _ in range(200)]
    for name, fn in (("lateral", lateral), ("longitudinal", longitudinal)):
        vals = np.stack([fn(torch.tensor(p), truth).numpy() for p in pts])
        assert (vals <= m[f"{name}_upper"] + 1e-9).all() and (vals >= m[f"{name}_lower"] - 1e-9).all()
    ade = np.stack([np.linalg.norm(p - fut, axis=-1).mean(-1) for p in pts])
    assert (ade <= m["ade_upper"] + 1e-9).all() and (ade >= m["ade_lower"] - 1e-9).all()
    # per step the farthest corner: with one step the ADE bound is attained at a corner
    one = box_metric_bounds(lo[:, :1], hi[:, :1], fut[:, :1], u[:, :1], n[:, :1], np.ones(b, bool))
    best = np.max([np.linalg.norm(c[:, :1] - fut[:, :1], axis=-1)[:, 0] for c in corners], axis=0)
    assert np.allclose(one["ade_upper"], best)
    assert np.isnan(box_metric_bounds(lo, hi, fut, u, n, np.zeros(b, bool))["lateral_upper"]).all()


def test_bounds_widen_with_the_radius():
    rng = np.random.default_rng(1)
    samples = rng.normal(0, 1, (6, 256))
    fut = np.zeros((3, 1, 2))
    u, n = np.tile([1.0, 0.0], (3, 1, 1)), np.tile([0.0, -1.0], (3, 1, 1))
    prev = None
    for r in (0.0, 0.1, 0.25, 0.5, 1.0):
        for fn in (lambda s: median_bounds(s, r, 0.5, 1e-4),
                   lambda s: clamped_mean_bounds(s, r, 0.5, 1e-4, -5.0, 5.0)):
            lo, hi = fn(samples)
            assert (lo <= hi).all()
        lo, hi = median_bounds(samples, r, 0.5, 1e-4)
        m = box_metric_bounds(lo.reshape(3, 1, 2), hi.reshape(3, 1, 2), fut, u, n, np.ones(3, bool))
        if prev is not None:
            assert (lo <= prev[0]).all() and (hi >= prev[1]).all()
            assert (m["ade_upper"] >= prev[2]["ade_upper"]).all()
            assert (m["lateral_upper"] >= prev[2]["lateral_upper"]).all()
            assert (m["longitudinal_lower"] <= prev[2]["longitudinal_lower"]).all()
        prev = (lo, hi, m)


@pytest.mark.parametrize("how", ["median", "mean"])
def test_coverage_on_a_linear_function_whose_worst_case_is_known(how):
    """f(x) = w . x under N(0, sigma^2 I): the median at x + delta is w . (x + delta), whose largest
    value over ||delta|| <= r is w . x + r ||w||, exactly the percentile bound (the worst case is
    tight). The certified upper bound must cover it in at least 1 - alpha of the trials; a bound
    computed at r / 10 must not."""
    rng = np.random.default_rng(2)
    w, sigma, r, alpha = np.array([0.6, -0.8, 0.0]), 0.5, 0.5, 0.05
    # the clamped mean's Hoeffding margin shrinks as 1 / sqrt(N): it needs more samples to tell r from r / 10
    n, trials = (200, 600) if how == "median" else (5000, 200)
    x = np.array([1.0, 2.0, 3.0])
    worst_median = w @ x + r * np.linalg.norm(w)  # -1.0 + 0.5
    out = (x + rng.normal(0, sigma, (trials, n, 3))) @ w  # (trials, N) samples of f
    if how == "median":
        upper = lambda radius: median_bounds(out, radius, sigma, alpha)[1]  # noqa: E731
    else:  # f clamped to [-3, 1] (4 standard deviations around w . x = -1): its mean is w . (x + delta)
        upper = lambda radius: clamped_mean_bounds(out, radius, sigma, alpha, -3.0, 1.0)[1]  # noqa: E731
    covered = upper(r) >= worst_median
    assert covered.mean() >= 1 - alpha - 3 * math.sqrt(alpha * (1 - alpha) / trials)
    assert (upper(r / 10) >= worst_median).mean() < 0.5


def test_settings_refuse_what_would_certify_nothing():
    with pytest.raises(ValueError, match="aggregate"):
        CertifySettings(aggregate="mode")
    with pytest.raises(ValueError, match="alpha"):
        CertifySettings(alpha=1.0)
    with pytest.raises(ValueError, match="samples"):
        CertifySettings(samples=1)
    assert CertifySettings().alpha_each(30) == pytest.approx(0.001 / 120)


# ---------------------------------------------------------------------------------------------
# On the smoke model


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    from trajrobust.predictor import DefendedPredictor
    from trajrobust.runner import RunConfig, Runner

    cache = tmp_path_factory.mktemp("certify-smoke") / "cache"
    runner = Runner(RunConfig(preset="smoke", cache_dir=cache, progress=False))
    predictor = DefendedPredictor(runner.model("original", "ade"), runner.defense("original"))
    return runner, predictor, cache


def test_the_smoothed_predictor_is_keyed_per_scenario_and_its_bounds_contain_it(smoke):
    from trajrobust.certify import certify

    runner, predictor, _ = smoke
    p = runner.preset
    settings = CertifySettings(samples=64, radii_m=(0.0, 0.25))
    kw = dict(seed=0, num_scales=p.model.num_scales, device="cpu", scenarios=6, progress=False)
    one = certify(predictor, runner.split("test"), p.eval_attack, settings, batch_size=1, **kw).records
    four = certify(predictor, runner.split("test"), p.eval_attack, settings, batch_size=4, **kw).records
    assert len(one) == 2 * one["scenario_id"].nunique() > 0
    pd.testing.assert_frame_equal(one, four, atol=1e-4, rtol=1e-4)  # batch size changes no draw
    zero = one[one["radius_m"] == 0.0]
    assert (zero["ade_lower"] <= zero["smoothed_ade"] + 1e-9).all()
    assert (zero["smoothed_ade"] <= zero["ade_upper"] + 1e-9).all()
    wider = one[one["radius_m"] == 0.25].set_index("scenario_id")
    assert (wider["ade_upper"] >= zero.set_index("scenario_id")["ade_upper"]).all()
    # the clamped mean: its Hoeffding interval at r = 0 holds the mean it estimates
    mean = certify(predictor, runner.split("test"), p.eval_attack, CertifySettings(samples=64, radii_m=(0.0,),
                   aggregate="mean"), batch_size=4, **kw).records
    assert (mean["ade_lower"] <= mean["smoothed_ade"] + 1e-9).all()
    assert (mean["smoothed_ade"] <= mean["ade_upper"]).all()
    # the smoothed predictor is a predictor: one mode, so every benign metric reads it
    from trajrobust.evaluate import evaluate_benign
    from trajrobust.smoothed import SmoothedPredictor

    smoothed = SmoothedPredictor(predictor, 0.5, 32)
    rec = evaluate_benign(smoothed, runner.split("test"), batch_size=8, num_scales=p.model.num_scales, device="cpu",
                          progress=False)
    assert np.isfinite(rec["ade"]).all() and np.allclose(rec["ade"], rec["min_ade"])


def test_the_attack_on_the_smoothed_model_stays_in_a_sound_box_and_leaves_a_wrong_one(smoke):
    """The soundness check: PGD with EOT at l2 radius r on the smoke model. Boxes certified at r are
    left (beyond the check's own confidence) by no more scenarios than alpha allows; boxes certified
    at r / 10 (a deliberately wrong bound) are left by more."""
    from trajrobust.certcheck import CheckSettings, soundness_check

    runner, predictor, _ = smoke
    p = runner.preset
    settings = CertifySettings(samples=128)
    check = CheckSettings(iterations=5, eot_samples=8, objectives=("ade", "lateral", "longitudinal"))
    kw = dict(seed=0, batch_size=8, num_scales=p.model.num_scales, device="cpu", check=check)
    sound = soundness_check(predictor, runner.split("test"), p.eval_attack, settings, 0.5, **kw)
    wrong = soundness_check(predictor, runner.split("test"), p.eval_attack, settings, 0.5, certify_radius_m=0.05, **kw)
    assert sound["scenarios"] == wrong["scenarios"] >= 5
    assert sound["confident_violations"] <= sound["allowed"] < sound["scenarios"]
    assert wrong["confident_violations"] > wrong["allowed"]
    assert wrong["max_excess_m"] > 0  # the attack moves the smoothed output out of the wrong box for real


def test_bench_certify_smoke_prints_writes_and_logs_its_run(smoke, tmp_path, capsys):
    from trajrobust.cli import main
    from trajrobust import store

    _, _, cache = smoke
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    out = tmp_path / "cert"
    assert main(["certify", "--preset", "smoke", "--defense", "original", "--samples", "128", "--scenarios", "4",
                 "--radii", "0.1,0.5", "--check-scenarios", "2", "--quiet", "--cache-dir", str(cache),
                 "--tracking-uri", uri, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "ADE bound (m)" in printed and "tracked in" in printed
    doc = json.loads((out / "certify.json").read_text())
    assert set(doc["radii"]) == {"0.1", "0.5"} and doc["settings"]["samples"] == 128
    rec = pd.read_parquet(out / "records.parquet")
    assert len(rec) == 2 * doc["scenarios"] and doc["scenarios"] == 4
    runs = store.kind_frame(store.resolve_uri(uri), "certify", ["synthetic"], None, finished=True)
    assert len(runs) == 1 and runs["params.samples"].iloc[0] == "128"
    assert math.isfinite(doc["radii"]["0.5"]["ade_upper"])  # N = 128 bounds r = 0.5 at sigma 0.5
    assert runs["metrics.certify.r0.5.ade_upper"].iloc[0] == pytest.approx(doc["radii"]["0.5"]["ade_upper"])
    assert runs["metrics.certify.benign_ade_base"].iloc[0] == pytest.approx(rec["base_ade"].mean())
    assert [c["scenarios"] for c in doc["checks"]] == [2, 2]
    logged = runs.iloc[0]
    assert logged["metrics.certify.r0.5.check_confident_violations"] <= logged["metrics.certify.r0.5.check_allowed"]
    # --no-track writes the same files and no run; a bad option is refused before any work
    assert main(["certify", "--preset", "smoke", "--samples", "128", "--scenarios", "4", "--quiet", "--no-track",
                 "--cache-dir", str(cache), "--out", str(tmp_path / "again"), "--radii", "0.1,0.5"]) == 0
    again = json.loads((tmp_path / "again" / "certify.json").read_text())
    assert again["radii"] == doc["radii"] and again["checks"] == []  # the same keyed draws, no check
    with pytest.raises(SystemExit):
        main(["certify", "--preset", "smoke", "--alpha", "1", "--no-track"])


@pytest.mark.parametrize("text", ["0.1,0.1", "0.1,,0.2", "0.5,0.50", ""])
def test_radii_named_twice_or_left_empty_are_refused(text):
    """A radius twice would count every scenario twice in its row; an empty item is a typo."""
    import argparse

    from trajrobust.cli.certify import radii_list

    with pytest.raises(argparse.ArgumentTypeError):
        radii_list(text)
    with pytest.raises(ValueError, match="differ"):
        CertifySettings(radii_m=(0.1, 0.1))


def test_a_check_larger_than_the_certified_draw_and_an_unwritable_out_fail_before_any_work(smoke, tmp_path, capsys):
    """The check attacks the certified draw's first K scenarios, so K > N is refused; an --out that
    cannot be written fails at once with the folder and the reason, before a model is trained."""
    from trajrobust.cli import main

    _, _, cache = smoke
    common = ["certify", "--preset", "smoke", "--samples", "16", "--quiet", "--no-track", "--cache-dir", str(cache)]
    assert main([*common, "--scenarios", "2", "--check-scenarios", "3", "--out", str(tmp_path / "c")]) == 2
    assert "--check-scenarios 3 is more than the 2 scenarios certified" in capsys.readouterr().err
    assert not (tmp_path / "c" / "certify.json").exists()
    assert main([*common, "--scenarios", "2", "--out", "/proc/trajrobust-cannot-be-here"]) == 2
    assert "--out /proc/trajrobust-cannot-be-here: cannot be written" in capsys.readouterr().err
    if os.geteuid() != 0:  # root writes into a read-only folder; /proc above is refused to everyone
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        try:
            assert main([*common, "--scenarios", "2", "--out", str(locked / "out")]) == 2
            assert f"--out {locked / 'out'}: cannot be written" in capsys.readouterr().err
        finally:
            locked.chmod(0o700)

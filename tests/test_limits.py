"""Physical limits as the reference makes them: ApolloScape's declared constants, the percentile
rule elsewhere, and limits that never depend on a preset's size cap."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import fixtures_real as fx  # noqa: E402

from trajrobust.api import DatasetOptions  # noqa: E402
from trajrobust.datasets import apolloscape as ap  # noqa: E402
from trajrobust.datasets.cache import load_split  # noqa: E402
from trajrobust.datasets.limits import (DEFAULT_PERCENTILE, PhysicalLimits, limits_from_tracks,  # noqa: E402
                                        parse_limits_rule, trace_over_limits)
from trajrobust.overrides import apply_overrides  # noqa: E402
from trajrobust.presets import QUICK  # noqa: E402


def test_apolloscape_declares_zhangs_constants_exactly():
    # Zhang et al., AdvTrajectoryPrediction prediction/dataset/apolloscape.py, per 0.5 s step
    lim = ap.ApolloScape.reference_limits
    assert lim is ap.ZHANG_LIMITS
    assert lim.speed == 10.539 / 0.5 and lim.lon_acc == 4.957 / 0.25 and lim.lat_acc == 0.956 / 0.25
    assert lim.lon_jerk == 8.418 / 0.125 and lim.lat_jerk == 1.577 / 0.125
    assert lim.as_dict() == pytest.approx({"speed": 21.078, "lon_acc": 19.828, "lat_acc": 3.824,
                                           "lon_jerk": 67.344, "lat_jerk": 12.616}, rel=1e-12)
    assert "Zhang" in lim.source


def test_limits_rule_parsing():
    assert parse_limits_rule("reference") == (True, DEFAULT_PERCENTILE)
    assert parse_limits_rule("max") == (False, None)
    assert parse_limits_rule("p99.9") == (False, 99.9)
    for bad in ("p0", "p101", "pct", "maximum", ""):
        with pytest.raises(ValueError, match="reference \\| p<percentile>"):
            parse_limits_rule(bad)
    assert apply_overrides(QUICK, ["limits=p95"]).limits == "p95"
    with pytest.raises(ValueError, match="limits rule"):
        apply_overrides(QUICK, ["limits=p200"])


def test_percentile_rule_and_max():
    rng = np.random.default_rng(0)
    tracks = [np.cumsum(rng.normal(size=(30, 2)), axis=0) for _ in range(20)]
    mx = limits_from_tracks(tracks, [0.1] * 20)
    pct = limits_from_tracks(tracks, [0.1] * 20, percentile=DEFAULT_PERCENTILE)
    assert (pct.as_array() < mx.as_array()).all()
    assert trace_over_limits(tracks[0], 0.1, mx) is False
    assert trace_over_limits(tracks[0] * 3, 0.1, mx) is True


def apollo_root(tmp_path: Path, n_train: int = 4) -> Path:
    root = tmp_path / "apollo"
    (root / "prediction_train").mkdir(parents=True)
    rng = np.random.default_rng(3)
    n, made = 0, 0
    while made < n_train:  # file names our hash split puts in train
        name = f"result_{n}_1_frame.txt"
        n += 1
        if ap.split_of(name) == "train":
            fx.write_apollo_txt(root / "prediction_train" / name, fx.apollo_rows(rng, num_frames=30, vehicles=4))
            made += 1
    return root


@pytest.mark.parametrize("reference", [True, False])
def test_a_size_cap_does_not_change_file_dataset_limits(tmp_path, reference):
    root = apollo_root(tmp_path)
    whole = load_split("apolloscape", "train", DatasetOptions(root=root, cache_dir=tmp_path / "c1",
                                                              reference_limits=reference))
    capped = load_split("apolloscape", "train", DatasetOptions(root=root, cache_dir=tmp_path / "c2",
                                                               sizes={"train": 5}, reference_limits=reference))
    assert len(capped) == 5 < len(whole)
    assert capped.limits == whole.limits
    if reference:
        assert whole.limits == ap.ZHANG_LIMITS
    else:
        assert f"p{DEFAULT_PERCENTILE:g}" in whole.limits.source and "4 files" in whole.limits.source


def test_a_size_cap_does_not_change_synthetic_limits(tmp_path):
    from trajrobust.datasets.synthetic import dataset as sd

    extra = {"lane_radius_m": 30.0, "segment_m": 4.0, "num_scales": 2, "limits_scenes": 24}
    small = load_split("synthetic", "train", DatasetOptions(sizes={"train": 8}, cache_dir=tmp_path / "a", extra=extra))
    sd._LIMITS.clear()  # recomputed, not remembered from the first build
    large = load_split("synthetic", "train", DatasetOptions(sizes={"train": 30}, cache_dir=tmp_path / "b", extra=extra))
    assert small.limits == large.limits and "first 24 train scenes" in small.limits.source
    assert isinstance(small.limits, PhysicalLimits)


def test_percentile_rule_lands_within_25_percent_of_zhangs_constants_on_apolloscape(tmp_path):
    from real_data import apolloscape_root

    from trajrobust.datasets.limits import LIMIT_NAMES, _profile_of_concatenated

    root = apolloscape_root()
    computed = load_split("apolloscape", "val", DatasetOptions(root=root, cache_dir=tmp_path, reference_limits=False,
                                                               sizes={"val": 10}))
    ratio = {k: getattr(computed.limits, k) / getattr(ap.ZHANG_LIMITS, k) for k in LIMIT_NAMES}
    assert all(0.75 <= r <= 1.25 for r in ratio.values()), ratio  # the README's table
    assert "32 files" in computed.limits.source  # the whole training split, whatever the cap
    # the default percentile is the one closest to the constants (smallest largest |log ratio|)
    ds = ap.ApolloScape()
    out = ds._parse(root, "train", DatasetOptions(root=root), lanes=False, capped=False)
    prof = _profile_of_concatenated([np.asarray(t, np.float64) for t in out.tracks], 0.5)

    def worst(p: float) -> float:
        return max(abs(np.log(np.percentile(prof[k], p) / getattr(ap.ZHANG_LIMITS, k))) for k in LIMIT_NAMES)

    assert all(worst(DEFAULT_PERCENTILE) <= worst(p) for p in np.round(np.arange(97.0, 99.51, 0.1), 1))

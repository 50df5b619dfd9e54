"""Lane invasion and off-road rule (trajrobust.planning) on hand-built straight-lane scenarios."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trajrobust.batch import collate
from trajrobust.planning import PlanningRule, lane_impact, summarise
from trajrobust.overrides import apply_overrides
from trajrobust.presets import get_preset

from scenario_factory import straight_scenario


def _batch(**kw):
    # heading 0, no curvature noise to speak of: the lane runs along +x through the last observed point
    return collate([straight_scenario(1, heading=0.0, speed=10.0, **kw)])


def _shifted(b, dx: float = 0.0, dy: float = 0.0) -> torch.Tensor:
    return b.fut.double() + torch.tensor([dx, dy], dtype=torch.float64)


def _impact(b, adv, benign=None, rule=PlanningRule()):
    return lane_impact(b, b.fut.double() if benign is None else benign, adv, rule)


@pytest.mark.parametrize("dy,invaded", [(0.5, 1.0), (-0.5, 1.0), (0.2, 0.0), (0.0, 0.0)])
def test_lateral_shift_beyond_threshold_invades_the_lane(dy, invaded):
    b = _batch()
    out = _impact(b, _shifted(b, dy=dy))
    for h in ("1s", "2s", "3s"):
        assert out[f"lane_invasion_{h}"][0] == invaded
        assert out[f"benign_lane_invasion_{h}"][0] == 0.0  # benign = truth here
        assert out[f"offroad_{h}"][0] == 0.0 and out[f"benign_offroad_{h}"][0] == 0.0


def test_displacement_along_the_lane_is_not_an_invasion():
    b = _batch()
    out = _impact(b, _shifted(b, dx=5.0))
    assert [out[f"lane_invasion_{h}"][0] for h in ("1s", "2s", "3s")] == [0.0, 0.0, 0.0]


def test_leaving_every_corridor_is_off_road_and_the_threshold_is_an_option():
    b = _batch()
    out = _impact(b, _shifted(b, dy=3.0))
    assert out["offroad_1s"][0] == 1.0 and out["benign_offroad_1s"][0] == 0.0
    wide = _impact(b, _shifted(b, dy=3.0), rule=PlanningRule(corridor_half_width_m=4.0, invasion_m=5.0))
    assert wide["offroad_1s"][0] == 0.0 and wide["lane_invasion_1s"][0] == 0.0


def test_benign_invasion_compares_the_benign_prediction_with_the_truth():
    b = _batch()
    out = _impact(b, _shifted(b, dy=0.4), benign=_shifted(b, dy=0.4))
    assert out["benign_lane_invasion_1s"][0] == 1.0 and out["lane_invasion_1s"][0] == 0.0


def test_unmeasurable_horizons_are_nan_not_zero():
    no_map = _impact(_batch(lanes=False), _shifted(_batch(lanes=False), dy=1.0))
    assert all(np.isnan(v[0]) for v in no_map.values())
    short = _batch(t_fut=15)  # 1.5 s of future at 10 Hz: no 2 s or 3 s horizon
    out = _impact(short, _shifted(short, dy=1.0))
    assert out["lane_invasion_1s"][0] == 1.0
    assert np.isnan(out["lane_invasion_2s"][0]) and np.isnan(out["offroad_3s"][0])
    # the lane graph reaches 80 m ahead; at 40 m/s the 3 s point (120 m) is beyond the map
    fast = collate([straight_scenario(1, heading=0.0, speed=40.0)])
    out = _impact(fast, _shifted(fast, dy=3.0))
    assert out["offroad_1s"][0] == 1.0 and np.isnan(out["offroad_3s"][0])


def test_reference_lane_must_point_the_way_the_prediction_travels():
    b = _batch()
    # reverse every lane segment: no lane points the way the car drives, so nothing is measured
    flipped = type(b)(**{**b.__dict__, "lane_vecs": -b.lane_vecs})
    out = _impact(flipped, _shifted(flipped, dy=1.0))
    assert np.isnan(out["lane_invasion_1s"][0]) and np.isnan(out["benign_lane_invasion_1s"][0])
    assert out["offroad_1s"][0] == 0.0  # off-road ignores direction: the road is still there


def test_summarise_gives_nan_aware_rates_and_measured_shares():
    import pandas as pd

    rec = pd.DataFrame({"lane_invasion_1s": [1.0, 0.0, np.nan, 1.0]})
    s = summarise(rec, PlanningRule(horizons_s=(1.0,)))
    assert s["lane_invasion_1s"] == pytest.approx(2 / 3) and s["measured_lane_invasion_1s"] == 0.75


def test_the_default_rule_stays_out_of_run_keys_and_a_changed_rule_is_keyed_and_checked():
    quick = get_preset("quick")
    assert "planning" not in quick.to_json()
    changed = apply_overrides(quick, ["planning.invasion_m=0.5"])
    assert changed.planning.invasion_m == 0.5 and changed.to_json()["planning"]["invasion_m"] == 0.5
    with pytest.raises(ValueError, match="planning.invasion_m"):
        apply_overrides(quick, ["planning.invasion_m=-1"])
    with pytest.raises(ValueError, match="planning has no field"):
        apply_overrides(quick, ["planning.width=1"])


def test_a_run_records_and_logs_the_rates(tmp_path):
    from trajrobust.runner import RunConfig, Runner
    from trajrobust.runkey import run_key
    from trajrobust.store import schema as S

    cfg = RunConfig(preset="smoke", defense="original", test_attacks=["lateral"], cache_dir=tmp_path, progress=False)
    runner = Runner(cfg)
    res = runner.run()
    rec = res.records[res.records["attack"] == "lateral"]
    assert {"lane_invasion_3s", "benign_offroad_1s"} <= set(rec.columns)
    rate = rec["lane_invasion_1s"].dropna().mean()
    assert res.attacks["lateral"]["lane_invasion_1s"] == pytest.approx(rate)
    metrics = S.result_metrics(res.benign, res.attacks)
    assert metrics["v1/lateral/lane_invasion_1s"] == pytest.approx(rate)
    assert "v1/lateral/measured_offroad_3s" in metrics
    changed = Runner(RunConfig(preset="smoke", defense="original", test_attacks=["lateral"], cache_dir=tmp_path,
                               progress=False, overrides=["planning.invasion_m=0.5"]))
    spec, spec2 = runner.spec("original", "none"), changed.spec("original", "none")
    assert run_key(spec, "model") == run_key(spec2, "model")  # the model is not retrained
    assert run_key(spec, "result", "lateral") != run_key(spec2, "result", "lateral")

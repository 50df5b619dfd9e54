"""The LaneGCN-style predictor: shapes with and without a map, frame invariance, gradients."""

import math

import torch

from scenario_factory import straight_scenario
from trajrobust.batch import collate
from trajrobust.model.factory import build_predictor
from trajrobust.model.lanegcn import LaneGCN, num_parameters
from trajrobust.model.loss import trajectory_loss
from trajrobust.presets import PAPER, SMOKE

torch.set_num_threads(1)


def _model(seed=0):
    torch.manual_seed(seed)
    return LaneGCN(SMOKE.model, 20, 30).eval()


def test_output_shapes_with_and_without_map():
    m = _model()
    with_map = collate([straight_scenario(i) for i in range(3)], num_scales=SMOKE.model.num_scales)
    p = m(with_map)
    assert p.traj.shape == (3, 6, 30, 2) and p.scores.shape == (3, 6) and p.top().shape == (3, 30, 2)
    no_map = collate([straight_scenario(i, lanes=False, n_nbr=0) for i in range(2)])
    p2 = m(no_map)
    assert p2.traj.shape == (2, 6, 30, 2) and torch.isfinite(p2.traj).all()


def test_prediction_rotates_and_translates_with_the_world():
    """Normalisation is inside the model: a rotated, shifted world gives the rotated prediction."""
    m = _model()
    a = straight_scenario(1, heading=0.3, origin=(0.0, 0.0))
    b = straight_scenario(1, heading=0.3 + math.pi / 2, origin=(50.0, 20.0))
    pa, pb = m(collate([a], num_scales=3)).top(), m(collate([b], num_scales=3)).top()
    rot = torch.tensor([[0.0, -1.0], [1.0, 0.0]])  # +90 degrees
    assert torch.allclose(pa @ rot.T, pb, atol=1e-3)


def test_gradient_reaches_world_frame_history_through_normalisation():
    m = _model()
    batch = collate([straight_scenario(i) for i in range(2)], num_scales=3)
    hist = batch.hist.clone().requires_grad_(True)
    m(batch, hist).top().sum().backward()
    assert hist.grad is not None and hist.grad.abs().sum() > 0


def test_loss_decreases_on_a_fixed_batch():
    torch.manual_seed(0)
    m = LaneGCN(SMOKE.model, 20, 30).train()
    batch = collate([straight_scenario(i) for i in range(4)], num_scales=3)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    first = None
    for _ in range(30):
        loss = trajectory_loss(m(batch), batch.fut)["total"]
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.5 * first


def test_paper_widths_match_lanegcn_size():
    n = num_parameters(build_predictor(PAPER.model, 20, 30))
    assert 3.3e6 < n < 4.1e6  # LaneGCN: about 3.7 M parameters


def test_batch_repeat_matches_single():
    m = _model()
    batch = collate([straight_scenario(i) for i in range(3)], num_scales=3)
    rep = batch.repeat(2)
    assert rep.size == 6 and rep.scenario_id[:2] == ["test-0", "test-0"]
    assert torch.allclose(m(rep).traj[::2], m(batch).traj, atol=1e-5)
    sel = batch.select([2, 0])
    assert torch.allclose(m(sel).traj[0], m(batch).traj[2], atol=1e-5)


def test_frame_rule_is_a_model_option_in_the_key():
    """``model.frame_frames=2`` is LaneGCN's own rule (the last displacement); it changes the model
    key, while the default (5) stays out of the preset's JSON, so earlier keys are unchanged."""
    import torch

    from trajrobust.model.lanegcn import frame_from_history
    from trajrobust.overrides import apply_overrides
    from trajrobust.presets import QUICK

    hist = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0], [4.6, 0.6]]])
    head = torch.tensor([float("nan")])
    _, u5 = frame_from_history(hist, head, 5)
    _, u2 = frame_from_history(hist, head, 2)
    assert torch.allclose(u2, torch.tensor([[0.6, 0.6]]) / 0.6 / 2 ** 0.5)
    assert float(u5[0, 1]) < float(u2[0, 1])
    one = apply_overrides(QUICK, ["model.frame_frames=2"])
    assert "frame_frames" not in QUICK.to_json()["model"] and one.to_json()["model"]["frame_frames"] == 2


def test_loss_options_come_from_the_config_and_stay_out_of_run_keys():
    """score_dist_m is LaneGCN's cls_th, top1_weight a smooth-L1 term on the highest-scored mode; both
    are out of the preset's JSON (every earlier run key) at their defaults."""
    from dataclasses import replace

    from trajrobust.api import Prediction
    from trajrobust.model.loss import loss_options

    g = torch.Generator().manual_seed(0)
    traj, scores, fut = torch.randn(5, 6, 4, 2, generator=g), torch.randn(5, 6, generator=g), torch.randn(5, 4, 2, generator=g)
    pred = Prediction(traj=traj, scores=scores)
    base = trajectory_loss(pred, fut, **loss_options(SMOKE.model))
    assert "top1" not in base and set(loss_options(SMOKE.model)) == {"score_weight", "cls_th", "top1_weight"}
    cfg = replace(SMOKE.model, top1_weight=0.5, score_dist_m=1e-6)  # no scenario within 1 um: no score loss
    out = trajectory_loss(pred, fut, **loss_options(cfg))
    top = traj[torch.arange(5), scores.argmax(1)]
    expect = torch.nn.functional.smooth_l1_loss(top, fut, reduction="none").sum(dim=(1, 2)).mean() / 4
    assert torch.allclose(out["top1"], expect) and float(out["cls"]) == 0.0
    assert torch.allclose(out["total"], out["reg"] + 0.5 * expect)
    assert "top1_weight" not in SMOKE.to_json()["model"] and "score_dist_m" not in SMOKE.to_json()["model"]
    assert replace(SMOKE, model=cfg).to_json()["model"]["top1_weight"] == 0.5


def test_gradient_clipping_is_an_option_that_keeps_earlier_keys_at_its_default():
    """train.grad_clip_norm (ours; LaneGCN clips nothing): out of the resolved preset, so of every run
    key, at its default 10; in it, and so in a new key, when changed; refused when not positive."""
    import pytest

    from trajrobust.overrides import apply_overrides

    assert SMOKE.train.grad_clip_norm == 10.0 and "grad_clip_norm" not in SMOKE.to_json()["train"]
    changed = apply_overrides(SMOKE, ["train.grad_clip_norm=1"])
    assert changed.train.grad_clip_norm == 1.0 and changed.to_json()["train"]["grad_clip_norm"] == 1.0
    with pytest.raises(ValueError, match="grad_clip_norm must be > 0"):
        apply_overrides(SMOKE, ["train.grad_clip_norm=0"])


def test_kinematics_input_gives_the_model_the_scale_its_normalisation_hides():
    """ActorNet's bias-free convolutions under GroupNorm see a history's scale only through its
    normalised features: ``model.kinematics_input`` adds each actor's raw last and mean displacement
    (metres). Off (the default) it is out of the preset's JSON, so every earlier run key stays, and
    the network has no such layer; on, the same path at two speeds gives features that differ more
    (measured at initialisation: 0.15 against 0.08 relative)."""
    from dataclasses import replace

    import pytest

    from trajrobust.overrides import apply_overrides
    from trajrobust.presets import QUICK, ModelConfig

    assert "kinematics_input" not in QUICK.to_json()["model"]
    on = apply_overrides(QUICK, ["model.kinematics_input=true"])
    assert on.to_json()["model"]["kinematics_input"] is True
    with pytest.raises(ValueError, match="kinematics_input must be true or false"):
        ModelConfig(kinematics_input=1)
    torch.manual_seed(0)
    plain = LaneGCN(SMOKE.model, 20, 30).eval()
    assert plain.kin_net is None and not any(k.startswith("kin_net") for k in plain.state_dict())
    torch.manual_seed(0)
    kin = LaneGCN(replace(SMOKE.model, kinematics_input=True), 20, 30).eval()
    assert any(k.startswith("kin_net") for k in kin.state_dict())

    def spread(model):  # relative feature change when the target's history is twice as fast
        slow = collate([straight_scenario(0, lanes=False, n_nbr=0)])
        fast = collate([straight_scenario(0, lanes=False, n_nbr=0)])
        fast.hist = fast.hist * 2.0  # same straight path, twice the displacement per frame
        a, _ = model.features(slow)
        b, _ = model.features(fast)
        return float((a - b).norm() / a.norm())

    assert spread(kin) > 1.5 * spread(plain)
    batch = collate([straight_scenario(i) for i in range(2)], num_scales=3)
    hist = batch.hist.clone().requires_grad_(True)
    kin(batch, hist).top().sum().backward()  # the attack's gradient still reaches the history
    assert hist.grad is not None and hist.grad.abs().sum() > 0

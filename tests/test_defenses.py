"""Each defense's own mechanism (docs/METHOD.md §4 and §5)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from scenario_factory import straight_scenario
from trajrobust.api import ScenarioSet
from trajrobust.attacks.feasibility import raised_limits, violations
from trajrobust.batch import collate
from trajrobust.datasets.limits import PhysicalLimits
from trajrobust.defenses import adversarial, ssat_training
from trajrobust.defenses.ssat_training import SSATOptions, fit_priors, ssat_update
from trajrobust.defenses.transforms import feasible_perturbation, smooth3, smooth_random_curves
from trajrobust.defenses.ssat_network import ssat_network
from trajrobust.model.factory import build_predictor
from trajrobust.model.ssat import SSATModel, semi_supervised_loss
from trajrobust.presets import SMOKE
from trajrobust.registry import ATTACKS, DEFENSES
from trajrobust.train import FitContext

torch.set_num_threads(1)
LIMITS = PhysicalLimits(speed=30.0, lon_acc=8.0, lat_acc=6.0, lon_jerk=60.0, lat_jerk=40.0)


def _set(n=8, offset=0, labels=True) -> ScenarioSet:
    sc = [straight_scenario(offset + i) for i in range(n)]
    if labels:
        sc = [replace(s, lat_label=i % 3, headway_s=1.0 + i % 4) for i, s in enumerate(sc)]
    return ScenarioSet("unit", "train", sc, LIMITS, 0.1, 20, 30, True)


def _ctx(tmp_path: Path, train_attack: str | None = None, train=None) -> FitContext:
    preset = replace(SMOKE, train=replace(SMOKE.train, batch_size=4, adv_epochs=1, aae_benign_epochs=1))
    models = {}

    def build(kind="lanegcn"):  # ctx.build_model() is the plain predictor's network here
        torch.manual_seed(0)
        predictor = build_predictor(preset.model, 20, 30)
        return ssat_network(predictor, preset.model, 20, 30) if kind == "ssat" else predictor

    def trained(name, options):
        if name not in models:
            models[name] = build("ssat" if name == "ssat-benign" else "lanegcn")
        m = build("ssat" if name == "ssat-benign" else "lanegcn")
        m.load_state_dict(models[name].state_dict())
        return m

    return FitContext(preset=preset, train_set=train or _set(), val_set=_set(4, 100), device=torch.device("cpu"),
                      seed=0, work_dir=tmp_path, build_model=build, benign_model=lambda: trained("original", {}),
                      trained=trained, train_attack=ATTACKS.get(train_attack)() if train_attack else None,
                      train_budget=preset.train_attack, progress=False)


# -- smoothing ---------------------------------------------------------------------------------

def test_smoothing_is_the_three_point_average_with_endpoints_kept_and_differentiable():
    hist = torch.tensor([[[0.0, 0.0], [1.0, 3.0], [2.0, 0.0], [3.0, 3.0], [4.0, 0.0]]], requires_grad=True)
    out = smooth3(hist)
    expected = torch.tensor([[[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 1.0], [4.0, 0.0]]])
    assert torch.allclose(out, expected)
    out.sum().backward()
    assert torch.allclose(hist.grad[0, :, 0], torch.tensor([4 / 3, 2 / 3, 1.0, 2 / 3, 4 / 3]))


def test_smoothing_defenses_preprocess_at_test_time():
    for name in ("train-smoothing", "test-smoothing"):
        d = DEFENSES.get(name)()
        h = torch.randn(2, 20, 2)
        assert torch.allclose(d.preprocess(h), smooth3(h))
    h = torch.randn(2, 20, 2)
    assert torch.equal(DEFENSES.get("original")().preprocess(h), h)


# -- augmentations -----------------------------------------------------------------------------

def _check_feasible(hist, applied, dt, eps=1.0):
    lim = raised_limits(hist, dt, LIMITS)
    v = violations(hist + applied, hist, dt, eps, lim)
    for name, excess in v.items():
        assert (excess <= 1e-9).all(), f"{name} violated by {float(excess.max())}"


def test_heuristic_curves_are_smooth_bounded_and_scaled_into_the_limits():
    gen = torch.Generator().manual_seed(0)
    delta = smooth_random_curves(64, 20, 1.0, gen)
    assert float(delta.norm(dim=-1).max()) <= 1.0 + 1e-6
    # smooth: second differences are small against the amplitude (unlike i.i.d. noise)
    assert float(delta.diff(dim=1).diff(dim=1).norm(dim=-1).mean()) < 0.1
    batch = collate([straight_scenario(i) for i in range(64 // 8)] * 8, num_scales=3)
    applied, theta = feasible_perturbation(batch.hist, delta, batch.dt, 1.0, LIMITS)
    _check_feasible(batch.hist, applied, batch.dt)
    assert float(theta.mean()) > 0.05  # smooth curves survive the jerk limits


def test_data_aug_perturbation_of_any_shape_is_kept_within_bound_and_limits():
    batch = collate([straight_scenario(i) for i in range(6)], num_scales=3)
    wild = torch.randn(6, 20, 2) * 3.0
    applied, _ = feasible_perturbation(batch.hist, wild, batch.dt, 1.0, LIMITS)
    _check_feasible(batch.hist, applied, batch.dt)


# -- adversarial training ----------------------------------------------------------------------

def test_standard_at_trains_only_on_successful_attacks(tmp_path, monkeypatch):
    ctx = _ctx(tmp_path, "ade")
    seen = []

    def fake_attack(ctx_, model, defense, batch, epoch, tau=0.5):
        success = torch.tensor([i % 2 == 0 for i in range(batch.size)])
        adv = batch.hist + 0.3
        return adversarial.AttackedBatch(adv, success, None, (adv - batch.hist).norm(dim=-1).mean(-1))

    monkeypatch.setattr("trajrobust.defenses.standard_at.attack_training_batch", fake_attack)
    d = DEFENSES.get("standard-at")()
    real_forward = type(ctx.benign_model()).forward

    def spy(self, batch, hist=None):
        if self.training:
            seen.append((batch.scenario_id, None if hist is None else hist.detach().clone(), batch.hist.clone()))
        return real_forward(self, batch, hist)

    monkeypatch.setattr(type(ctx.benign_model()), "forward", spy)
    d.fit(ctx)
    assert seen, "no training step ran"
    for ids, hist, benign in seen:
        assert len(ids) == 2  # batch of 4, successes at positions 0 and 2
        assert torch.allclose(hist, benign + 0.3)  # trained on the adversarial history


def test_success_rule_uses_tau_in_the_attacked_direction():
    from trajrobust.attacks.pgd import attack_success

    lat, left = ATTACKS.get("lateral")(), ATTACKS.get("lateral-left")()
    b = torch.tensor([0.0, 0.0, 0.0])
    a = torch.tensor([0.6, 0.4, -0.7])
    assert attack_success(lat, b, a).tolist() == [True, False, False]
    assert attack_success(left, b, a).tolist() == [False, False, True]


# -- SSAT --------------------------------------------------------------------------------------

def test_ssat_latent_shapes_and_priors():
    m = SSATModel(SMOKE.model, 20, 30)
    p = m(collate([straight_scenario(i) for i in range(5)], num_scales=3))
    e = p.extras
    assert e["z_lon"].shape == (5,) and (e["z_lon"] > 0).all()
    assert e["z_lat"].shape == (5, 3) and torch.allclose(e["z_lat"].sum(-1), torch.ones(5))
    assert e["z_gauss"].shape == (5, SMOKE.model.z_gauss_dim)
    train = _set(12)
    info = fit_priors(m, train, "refit")
    assert np.allclose([info["lat_p0"], info["lat_p1"], info["lat_p2"]], [1 / 3] * 3)
    hw = np.array([s.headway_s for s in train.scenarios])
    assert math.isclose(info["lon_mu"], float(np.log(hw).mean()), rel_tol=1e-6)
    paper = fit_priors(m, train, "paper")
    assert math.isclose(paper["lon_mu"], 0.0682) and math.isclose(paper["lon_sigma"], 0.647)
    s = m.priors.sample(2000, torch.device("cpu"), torch.Generator().manual_seed(0))
    assert (s["lon"] > 0).all() and torch.allclose(s["lat"].sum(-1), torch.ones(2000))
    assert set(s["lat"].argmax(-1).tolist()) == {0, 1, 2}


def test_semi_supervised_terms_are_masked_by_their_own_label():
    m = SSATModel(SMOKE.model, 20, 30)
    p = m(collate([straight_scenario(i) for i in range(4)], num_scales=3))
    lat = torch.tensor([0, -1, 2, -1])
    hw = torch.tensor([1.5, 2.0, float("nan"), float("nan")])
    base = semi_supervised_loss(p, lat, hw)
    # an unlabelled sample's (absent) label cannot matter: change what the -1 / NaN entries hide
    other = semi_supervised_loss(p, lat, torch.tensor([1.5, 2.0, float("nan"), float("nan")]))
    assert torch.allclose(base["semi"], other["semi"])
    ce = torch.nn.functional.cross_entropy(p.extras["z_lat_logits"][[0, 2]], torch.tensor([0, 2]))
    assert torch.allclose(base["semi_lat"], ce)
    se = ((torch.tensor([1.5, 2.0]) - p.extras["z_lon"][:2]) ** 2).mean()
    assert torch.allclose(base["semi_lon"], se)
    none = semi_supervised_loss(p, torch.full((4,), -1), torch.full((4,), float("nan")))
    assert float(none["semi"].detach()) == 0.0


def test_flip_reweighting_multiplies_the_flipped_samples_terms():
    m = SSATModel(SMOKE.model, 20, 30)
    p = m(collate([straight_scenario(i) for i in range(2)], num_scales=3))
    lat, hw = torch.tensor([1, 2]), torch.tensor([float("nan"), float("nan")])
    w = torch.tensor([5.0, 1.0])
    ce = torch.nn.functional.cross_entropy(p.extras["z_lat_logits"], lat, reduction="none")
    weighted = semi_supervised_loss(p, lat, hw, w)
    assert torch.allclose(weighted["semi_lat"], (5 * ce[0] + ce[1]) / 2)


def test_unsup_ssat_has_no_semi_supervised_term():
    m = SSATModel(SMOKE.model, 20, 30)
    batch = collate([straight_scenario(i) for i in range(4)], num_scales=3)
    d_opt = torch.optim.Adam(m.discriminator_parameters())
    gen = torch.Generator().manual_seed(0)
    out = ssat_update(m, d_opt, batch, batch.hist, SSATOptions(semi=False), None, gen)
    assert "semi" not in out
    relabelled = replace(batch, lat_label=torch.tensor([2, 2, 2, 2]), headway=torch.tensor([9.0] * 4))
    out2 = ssat_update(m, torch.optim.SGD(m.discriminator_parameters(), lr=0.0), relabelled, batch.hist,
                       SSATOptions(semi=False), None, torch.Generator().manual_seed(0))
    assert torch.allclose(out["traj"] + 0.1 * out["gen"], out["total"].detach())
    assert "semi" not in out2
    assert DEFENSES.get("unsup-ssat")().opts.semi is False and DEFENSES.get("ssat")().opts.semi is True


def test_discriminator_step_updates_only_discriminators():
    m = SSATModel(SMOKE.model, 20, 30)
    batch = collate([straight_scenario(i) for i in range(4)], num_scales=3)
    before_g = [p.detach().clone() for p in m.main_parameters()]
    before_d = [p.detach().clone() for p in m.discriminator_parameters()]
    d_opt = torch.optim.Adam(m.discriminator_parameters(), lr=1e-2)
    ssat_update(m, d_opt, batch, batch.hist, SSATOptions(), None, torch.Generator().manual_seed(0))
    assert all(torch.equal(a, b) for a, b in zip(before_g, m.main_parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(before_d, m.discriminator_parameters()))


def test_mixup_ratio_arithmetic(tmp_path, monkeypatch):
    """input reading: x = lam x_adv + (1 - lam) x_benign (= benign + lam delta) on successful samples;
    ratio reading: ceil(n_adv / r) benign samples join the n_adv adversarial ones."""
    calls = []

    def fake_update(model, d_opt, batch, hist, opts, weights, gen):
        calls.append((batch.hist.clone(), hist.clone(), None if weights is None else weights.clone()))
        return {"total": hist.sum() * 0.0 + model.decoder_in[0].weight.sum() * 0.0}

    monkeypatch.setattr(ssat_training, "ssat_update", fake_update)
    delta = 0.8

    def fake_attack(ctx_, model, defense, batch, epoch, tau=0.5):
        b = batch.size
        pred = type("P", (), {"extras": {"z_lat": torch.nn.functional.one_hot(torch.full((b,), 1), 3).float()}})()
        return adversarial.AttackedBatch(batch.hist + delta, torch.tensor([True, True, True, False][:b]), pred,
                                         torch.full((b,), delta))

    monkeypatch.setattr(ssat_training, "attack_training_batch", fake_attack)
    ctx = _ctx(tmp_path / "input", "ade")
    d = DEFENSES.get("mixup-ssat")()
    ssat_training.fit_adversarial_ssat(ctx, d, SSATModel(ctx.preset.model, 20, 30), d.opts)
    for benign, mixed, _ in calls:
        lam = (mixed - benign)[:, 0, 0] / delta
        assert benign.shape[0] == 3
        assert ((lam > 0) & (lam < 1)).all()
        assert torch.allclose(mixed, benign + lam[:, None, None] * delta, atol=1e-5)
    calls.clear()
    ctx = _ctx(tmp_path / "ratio", "ade")
    d = DEFENSES.get("mixup-ssat")(mixup="ratio", mixup_ratio=2.0)
    ssat_training.fit_adversarial_ssat(ctx, d, SSATModel(ctx.preset.model, 20, 30), d.opts)
    for benign, mixed, weights in calls:
        assert mixed.shape[0] == 3 + math.ceil(3 / 2)
        assert torch.allclose(mixed[:3], benign[:3] + delta)  # the adversarial ones
        assert torch.allclose(mixed[3:], benign[3:])  # the benign ones


def test_flip_weights_in_algorithm_1(tmp_path, monkeypatch):
    """Labels 0,1,2,0 with the attacked class 1 everywhere: samples 0, 2 (and 3) are flipped."""
    calls = []

    def fake_update(model, d_opt, batch, hist, opts, weights, gen):
        calls.append((batch.lat_label.clone(), weights.clone()))
        return {"total": model.decoder_in[0].weight.sum() * 0.0}

    def fake_attack(ctx_, model, defense, batch, epoch, tau=0.5):
        b = batch.size
        pred = type("P", (), {"extras": {"z_lat": torch.nn.functional.one_hot(torch.full((b,), 1), 3).float()}})()
        return adversarial.AttackedBatch(batch.hist, torch.ones(b, dtype=torch.bool), pred, torch.zeros(b))

    monkeypatch.setattr(ssat_training, "ssat_update", fake_update)
    monkeypatch.setattr(ssat_training, "attack_training_batch", fake_attack)
    ctx = _ctx(tmp_path, "lateral")
    d = DEFENSES.get("ssat")()
    ssat_training.fit_adversarial_ssat(ctx, d, SSATModel(ctx.preset.model, 20, 30), d.opts)
    assert calls
    for labels, weights in calls:
        expected = torch.where((labels >= 0) & (labels != 1), torch.tensor(5.0), torch.tensor(1.0))
        assert torch.allclose(weights, expected)


@pytest.mark.parametrize("name", ["original", "train-smoothing", "test-smoothing", "heuristic-aug", "data-aug",
                                  "standard-at", "ssat", "mixup-ssat", "unsup-ssat"])
def test_every_paper_defense_is_registered_with_its_train_attack_rule(name):
    cls = DEFENSES.get(name)
    assert cls.uses_train_attack == (name in ("standard-at", "ssat", "mixup-ssat", "unsup-ssat"))

"""No code path assumes CPU: a training step, an attack and an evaluation all run on the device
taken from one setting (TRAJROBUST_TEST_DEVICE, default cpu; set it to cuda on a GPU machine)."""

from __future__ import annotations

import os
from dataclasses import replace

import torch

from scenario_factory import straight_scenario
from trajrobust.api import ScenarioSet
from trajrobust.attacks.pgd import run_attack
from trajrobust.batch import collate
from trajrobust.datasets.limits import PhysicalLimits
from trajrobust.evaluate import evaluate_benign
from trajrobust.defenses.ssat_network import ssat_network
from trajrobust.model.factory import build_predictor
from trajrobust.model.loss import trajectory_loss
from trajrobust.predictor import DefendedPredictor
from trajrobust.presets import SMOKE
from trajrobust.registry import ATTACKS, DEFENSES

DEVICE = torch.device(os.environ.get("TRAJROBUST_TEST_DEVICE", "cpu"))
LIMITS = PhysicalLimits(30.0, 8.0, 6.0, 60.0, 40.0)
torch.set_num_threads(1)


def test_train_attack_and_evaluate_on_one_device():
    scen = [straight_scenario(i) for i in range(6)]
    for kind in ("lanegcn", "ssat"):
        model = build_predictor(SMOKE.model, 20, 30)
        model = (ssat_network(model, SMOKE.model, 20, 30) if kind == "ssat" else model).to(DEVICE)
        batch = collate(scen, num_scales=SMOKE.model.num_scales).to(DEVICE)
        assert batch.hist.device.type == DEVICE.type and batch.edges["suc0"].device.type == DEVICE.type
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        loss = trajectory_loss(model(batch), batch.fut)["total"]
        loss.backward()
        opt.step()
        predictor = DefendedPredictor(model, DEFENSES.get("test-smoothing")())
        budget = replace(SMOKE.eval_attack, iterations=3, restarts=2)
        res = run_attack(predictor, batch, ATTACKS.get("lateral")(), budget, LIMITS, seed=0)
        assert res.adv_hist.device.type == DEVICE.type
        assert (res.adv_hist - batch.hist).norm(dim=-1).max() <= 1.0 + 1e-5
        test = ScenarioSet("unit", "test", scen, LIMITS, 0.1, 20, 30, True)
        rec = evaluate_benign(predictor, test, batch_size=4, num_scales=SMOKE.model.num_scales, device=DEVICE,
                              progress=False)
        assert len(rec) == 6 and rec["ade"].notna().all()

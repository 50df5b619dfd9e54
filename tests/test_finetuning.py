"""Fine-tuning schedules (issue 12): start rates tied to where the benign schedule ended, decay
within the stage, frozen warm-up groups, SSAT's decoder from the trained head, the benign term."""

from __future__ import annotations

import json

import pytest
import torch

from trajrobust.defenses.ssat_network import ssat_network
from trajrobust.model.factory import build_predictor
from trajrobust.presets import PRESETS, SMOKE, TrainConfig
from trajrobust.train import EPOCH_LOG, ParamGroup, fit_stage, lr_factor, read_epoch_logs

from test_defenses import _ctx  # noqa: E402


def test_finetune_rate_starts_where_the_benign_schedule_ended():
    quick = PRESETS["quick"].train
    assert quick.final_lr == pytest.approx(1e-3 / 100)  # 1e-3, divided at epochs 10 and 14 of 16
    assert quick.finetune_lr == pytest.approx(quick.final_lr * quick.finetune_lr_scale)
    # the 5e-6 start chosen on validation (as x 0.25 of the earlier 2e-3 schedule) is kept, at real too
    assert quick.finetune_lr == pytest.approx(5e-6) == PRESETS["real"].train.finetune_lr
    assert quick.aae_lr == pytest.approx(5e-6) == PRESETS["real"].train.aae_lr
    assert PRESETS["paper"].train.finetune_lr == pytest.approx(1e-4)  # 1e-3 / 10 at epoch 32 of 36
    # a step at or after the last epoch never happens
    assert TrainConfig(epochs=4, batch_size=8, lr=1e-3, lr_steps=(4,)).final_lr == pytest.approx(1e-3)
    with pytest.raises(ValueError, match="finetune_decay"):
        TrainConfig(epochs=1, batch_size=1, finetune_decay="linear")


def test_cosine_decays_within_the_stage_and_step_keeps_lanegcn_steps():
    n, epochs = 10, 2
    f = [lr_factor("cosine", e, s, n, epochs) for e in range(epochs) for s in range(n)]
    assert f[0] == pytest.approx(1.0)
    assert all(a > b for a, b in zip(f, f[1:]))  # strictly decreasing, per step
    assert f[-1] > 0.05 and f[-1] < 0.1
    assert lr_factor("step", 3, 0, n, 5, (2, 4)) == pytest.approx(0.1)
    assert lr_factor("step", 4, 0, n, 5, (2, 4)) == pytest.approx(0.01)
    assert lr_factor("constant", 1, 5, n, epochs) == 1.0
    with pytest.raises(ValueError, match="schedule"):
        lr_factor("linear", 0, 0, n, epochs)


def test_frozen_group_does_not_move_during_warmup_then_trains(tmp_path):
    ctx = _ctx(tmp_path)
    model = ctx.build_model()
    head = list(model.head.parameters())
    rest = [p for n, p in model.named_parameters() if not n.startswith("head.")]
    before = [p.detach().clone() for p in rest]

    def step(m, batch, epoch):
        from trajrobust.model.loss import trajectory_loss

        return trajectory_loss(m(batch, batch.hist), batch.fut, batch.has_fut)

    fit_stage(ctx, model, "warm", step, epochs=1, lr=1e-3,
              groups=[ParamGroup(head, 1e-3), ParamGroup(rest, 1e-3, frozen_epochs=1)], schedule="cosine")
    assert all(torch.equal(a, b) for a, b in zip(before, rest))  # frozen for its one epoch
    model2 = ctx.build_model()
    rest2 = [p for n, p in model2.named_parameters() if not n.startswith("head.")]
    fit_stage(ctx, model2, "joint", step, epochs=2, lr=1e-3,
              groups=[ParamGroup(list(model2.head.parameters()), 1e-3), ParamGroup(rest2, 1e-3, frozen_epochs=1)],
              schedule="cosine")
    start = build_predictor(ctx.preset.model, 20, 30)
    assert any(not torch.equal(a, b) for a, b in zip(rest2, [p for n, p in start.named_parameters()
                                                            if not n.startswith("head.")]))
    rows = read_epoch_logs(tmp_path)
    assert [(r["stage"], r["epoch"]) for r in rows] == [("warm", 0), ("joint", 0), ("joint", 1)]


def test_epoch_log_counts_an_epoch_once_after_a_resume(tmp_path):
    d = tmp_path / "stage"
    d.mkdir()
    lines = [{"stage": "stage", "epoch": 0, "train_total": 2.0}, {"stage": "stage", "epoch": 0, "train_total": 1.0}]
    (d / EPOCH_LOG).write_text("".join(json.dumps(x) + "\n" for x in lines))
    assert read_epoch_logs(tmp_path) == [lines[1]]
    (d / EPOCH_LOG).write_text("{not json\n")
    with pytest.raises(ValueError, match="line 1 is not JSON"):
        read_epoch_logs(tmp_path)


def test_ssat_decoder_starts_from_the_trained_head():
    cfg = SMOKE.model
    torch.manual_seed(1)
    lanegcn = build_predictor(cfg, 20, 30)
    ssat = ssat_network(build_predictor(cfg, 20, 30), cfg, 20, 30)
    ssat.load_pretrained(lanegcn)
    for (n, a), (_, b) in zip(ssat.decoder.state_dict().items(), lanegcn.head.state_dict().items()):
        assert torch.equal(a, b), n
    ids = {id(p) for p in ssat.new_parameters()} | {id(p) for p in ssat.pretrained_parameters()}
    assert ids == {id(p) for p in ssat.main_parameters()}  # every trained parameter is in one group
    assert not ({id(p) for p in ssat.new_parameters()} & {id(p) for p in ssat.pretrained_parameters()})


def test_benign_weight_adds_the_benign_loss(tmp_path, monkeypatch):
    from trajrobust.defenses import adversarial
    from trajrobust.registry import DEFENSES

    def no_success(ctx_, model, defense, batch, epoch, tau=0.5):
        b = batch.size
        return adversarial.AttackedBatch(batch.hist, torch.zeros(b, dtype=torch.bool), None, torch.zeros(b))

    monkeypatch.setattr("trajrobust.defenses.standard_at.attack_training_batch", no_success)
    losses = {}
    for w in (0.0, 1.0):
        ctx = _ctx(tmp_path / str(w), "ade")
        seen = []
        ctx.log = lambda stage, metrics, epoch: seen.append(metrics)
        DEFENSES.get("standard-at")(benign_weight=w).fit(ctx)
        losses[w] = seen[-1]["train_total"]
    assert losses[0.0] == 0.0  # Algorithm 1: nothing succeeded, nothing to learn from
    assert losses[1.0] > 0.0
    with pytest.raises(ValueError, match="benign_weight"):
        DEFENSES.get("standard-at")(benign_weight=-1)

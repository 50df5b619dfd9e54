"""The training loop every defense uses: epochs, Adam with a step schedule, per-epoch
checkpoints (resume where it stopped), deterministic shuffling, tqdm progress.

A defense supplies a ``step_fn(model, batch, epoch) -> dict`` returning at least ``"total"`` (the
loss to minimise) and any logged scalars; :func:`fit_stage` does the rest.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch
from tqdm.auto import tqdm

from trajrobust.api import ScenarioSet
from trajrobust.batch import Batch, collate
from trajrobust.checkpoint import load_or_discard, load_state, save_state, save_weights
from trajrobust.presets import AttackBudget, Preset
from trajrobust.progress import bar_disabled

StepFn = Callable[[torch.nn.Module, Batch, int], dict[str, torch.Tensor]]
#: Per-epoch metrics of a stage, one JSON object a line, beside its checkpoints.
EPOCH_LOG = "epochs.jsonl"
#: The per-epoch figures printed after each epoch (all are logged): metric -> printed name.
SHOWN = {"train_total": "train_total", "val_ade": "val_ade", "val_min_ade": "val_min_ade", "val_cv_ade": "val_cv_ade",
         "train_success_rate": "attack_success", "train_attack_deviation_m": "attack_deviation_m",
         "train_attack_added_ade_m": "attack_added_ade_m", "train_attack_objective_gain": "attack_objective_gain"}


@dataclass
class FitContext:
    """Everything a defense's ``fit`` needs."""

    preset: Preset
    train_set: ScenarioSet
    val_set: ScenarioSet
    device: torch.device
    seed: int
    work_dir: Path  # this model's checkpoint folder (keyed by the model key)
    build_model: Callable[[], torch.nn.Module]  # a fresh network of this defense, on the device
    benign_model: Callable[[], torch.nn.Module]  # a copy of the cached `original` model (trained on demand)
    # a copy of another defense's trained model (keyed with train attack `none`), e.g. the shared
    # benign AAE model of the SSAT family: trained(name, options)
    trained: Callable[[str, dict], torch.nn.Module] = None  # type: ignore[assignment]
    train_attack: Any = None  # an Attack instance or None
    train_budget: AttackBudget | None = None
    options: dict[str, Any] = field(default_factory=dict)  # defense options (resolved)
    log: Callable[[str, dict[str, float], int], None] = lambda stage, metrics, step: None
    progress: bool = True
    amp: bool = False  # bfloat16 autocast of training steps on CUDA (evaluation and attacks stay fp32)

    @property
    def num_scales(self) -> int:
        return self.preset.model.num_scales


def batches(scenarios: ScenarioSet, batch_size: int, num_scales: int, *, shuffle_seed: int | None = None,
            device: torch.device | str = "cpu") -> Iterator[tuple[np.ndarray, Batch]]:
    """Batches in a seeded order (``shuffle_seed`` None = file order); yields (indices, batch)."""
    n = len(scenarios.scenarios)
    order = np.arange(n)
    if shuffle_seed is not None:
        order = np.random.default_rng(shuffle_seed).permutation(n)
    for i in range(0, n, batch_size):
        idx = order[i:i + batch_size]
        yield idx, collate([scenarios.scenarios[j] for j in idx], num_scales=num_scales).to(device)


@dataclass
class ParamGroup:
    """Parameters trained at their own start rate; frozen (rate 0) for the stage's first
    ``frozen_epochs`` epochs (e.g. a pretrained extractor while new layers warm up)."""

    params: list
    lr: float
    frozen_epochs: int = 0


def lr_factor(schedule: str, epoch: int, step: int, n_batches: int, epochs: int,
              lr_steps: tuple[int, ...] = ()) -> float:
    """The multiplier of every start rate at (epoch, step): ``"step"`` divides by 10 at each epoch
    of ``lr_steps``; ``"cosine"`` decays per step from 1 to 5 % over the stage; ``"constant"`` is 1."""
    if schedule == "step":
        return 0.1 ** sum(epoch >= s for s in lr_steps)
    if schedule == "constant":
        return 1.0
    if schedule == "cosine":
        t = (epoch * n_batches + step) / max(epochs * n_batches, 1)
        return 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * t))
    raise ValueError(f"unknown learning-rate schedule {schedule!r}; valid: step, cosine, constant")


def finetune(ctx: FitContext) -> dict[str, Any]:
    """``fit_stage`` arguments of a stage that starts from a trained model: the preset's fine-tuning
    start rate (tied to where the benign schedule ended) and its decay."""
    tc = ctx.preset.train
    return {"lr": tc.finetune_lr, "schedule": tc.finetune_decay}


def fit_stage(ctx: FitContext, model: torch.nn.Module, stage: str, step_fn: StepFn, *, epochs: int,
              lr: float, lr_steps: tuple[int, ...] = (), params: list | None = None,
              groups: list[ParamGroup] | None = None, schedule: str = "step",
              extra_optimizers: dict[str, torch.optim.Optimizer] | None = None,
              eval_fn: Callable[[torch.nn.Module], dict[str, float]] | None = None) -> torch.nn.Module:
    """Train ``model`` for ``epochs`` with checkpoints in ``ctx.work_dir/stage``; resumable.

    ``params`` (default all) train at ``lr``, or ``groups`` each at its own rate; every rate (also
    the extra optimisers') follows ``schedule`` (:func:`lr_factor`). The final weights land in
    ``<stage>/final.safetensors``; when it exists the stage is done and is loaded, not retrained.
    Each epoch ends with ``<stage>/last.pt`` (weights, optimisers, epoch): an interrupted run
    resumes from the epoch after it.
    """
    stage_dir = ctx.work_dir / stage
    final = stage_dir / "final.safetensors"
    if load_or_discard(model, final, ctx.device, warn=tqdm.write):
        return model.to(ctx.device)
    if groups is None:
        groups = [ParamGroup(list(model.parameters()) if params is None else list(params), lr)]
    params = [p for g in groups for p in g.params]
    opt = torch.optim.Adam([{"params": g.params, "lr": g.lr} for g in groups],
                           weight_decay=ctx.preset.train.weight_decay)
    optimizers = {"main": opt, **(extra_optimizers or {})}
    base_lrs = {k: [g["lr"] for g in o.param_groups] for k, o in optimizers.items()}  # before any resume
    frozen = {"main": [g.frozen_epochs for g in groups]}
    start = 0
    last = stage_dir / "last.pt"
    if last.exists():
        state = load_state(last, ctx.device)
        model.load_state_dict(state["model"])
        for name, o in optimizers.items():
            o.load_state_dict(state["optim"][name])
        start = int(state["epoch"]) + 1
        tqdm.write(f"[{stage}] resuming after epoch {start} of {epochs} from {last}")
    if ctx.progress and start < epochs:  # the model key bench run's plan names (its checkpoint folder's name)
        tqdm.write(f"[{stage}] training model {ctx.work_dir.name}: epochs {start + 1}-{epochs}")
    bs = ctx.preset.train.batch_size
    n_batches = math.ceil(len(ctx.train_set) / bs)
    def set_rates(epoch: int, step: int) -> None:
        factor = lr_factor(schedule, epoch, step, n_batches, epochs, lr_steps)
        for name, o in optimizers.items():
            for i, (g, base) in enumerate(zip(o.param_groups, base_lrs[name])):
                held = epoch < frozen.get(name, [0] * len(base_lrs[name]))[i]
                g["lr"] = 0.0 if held else base * factor

    metrics: dict[str, float] = {}
    for epoch in range(start, epochs):
        set_rates(epoch, 0)
        model.train()
        sums: dict[str, float] = {}
        t0 = time.time()
        bar = tqdm(batches(ctx.train_set, bs, ctx.num_scales, shuffle_seed=ctx.seed * 1000 + epoch,
                           device=ctx.device), total=n_batches, desc=f"{stage} epoch {epoch + 1}/{epochs}",
                   leave=False, disable=bar_disabled(ctx.progress), mininterval=1.0)
        for i_batch, (_, batch) in enumerate(bar):
            if schedule == "cosine":
                set_rates(epoch, i_batch)
            with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=ctx.amp and ctx.device.type == "cuda"):
                out = step_fn(model, batch, epoch)
            loss = out["total"]
            if not bool(torch.isfinite(loss.detach())):
                raise RuntimeError(f"training stage {stage!r}, epoch {epoch + 1}/{epochs}, batch {i_batch + 1}: the loss "
                                   f"is {float(loss.detach())} (not finite); nothing was saved for this stage. Look for "
                                   f"absurd coordinates in the data (bench data inspect) or lower the learning rate")
            if loss.requires_grad:
                opt.zero_grad(set_to_none=True)
                loss.backward()
                for g, held in zip(groups, frozen["main"]):
                    if epoch < held:  # frozen: no gradient, so neither the clipping nor Adam's moments see it
                        for p in g.params:
                            p.grad = None
                torch.nn.utils.clip_grad_norm_(params, ctx.preset.train.grad_clip_norm)
                opt.step()
            for k, v in out.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach() if isinstance(v, torch.Tensor) else v)
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
        metrics = {f"train_{k}": v / n_batches for k, v in sums.items()}
        metrics["epoch_seconds"] = time.time() - t0
        if eval_fn is not None:
            model.eval()
            with torch.no_grad():
                metrics.update(eval_fn(model))
        ctx.log(stage, metrics, epoch)
        stage_dir.mkdir(parents=True, exist_ok=True)
        with (stage_dir / EPOCH_LOG).open("a") as fh:  # kept with the weights: bench run shows it later too
            fh.write(json.dumps({"stage": stage, "epoch": epoch, **metrics}) + "\n")
        shown = ", ".join(f"{SHOWN[k]}={v:.3f}" for k, v in metrics.items() if k in SHOWN)
        if ctx.progress:
            tqdm.write(f"[{stage}] epoch {epoch + 1}/{epochs}: {shown} ({metrics['epoch_seconds']:.0f}s)")
        save_state(last, {"model": model.state_dict(), "optim": {k: o.state_dict() for k, o in optimizers.items()},
                          "epoch": epoch})
    if eval_fn is not None:  # the stage's end, judged before it is saved as done
        if "val_ade" not in metrics:  # resumed after its last epoch: judged again, not retrained
            model.eval()
            with torch.no_grad():
                metrics = eval_fn(model)
        check_beats_cv(ctx.preset, stage, metrics, stage_dir / EPOCH_LOG)
    save_weights(model, final, {"stage": stage, "epochs": epochs})
    return model


def read_epoch_logs(work_dir: Path) -> list[dict[str, Any]]:
    """Every stage's per-epoch metrics under a model's folder, in the order they were trained (an
    epoch logged twice, by a run killed before its checkpoint and then resumed, counts once: the
    last)."""
    rows: dict[tuple[str, int], dict[str, Any]] = {}
    for path in sorted(Path(work_dir).glob(f"*/{EPOCH_LOG}"), key=lambda p: p.stat().st_mtime):
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}: line {n} is not JSON ({exc.msg}); delete the file to drop the log") from None
            rows[(str(row.get("stage")), int(row.get("epoch", 0)))] = row
    return list(rows.values())


def validation_metrics(pred_fn: Callable, val_set: ScenarioSet, batch_size: int, num_scales: int,
                       device: torch.device | str) -> dict[str, float]:
    """Benign validation ADE / minADE_6 of the top mode of ``pred_fn(batch, hist)``, constant
    velocity's ADE on the same scenarios (``val_cv_ade``: the bar a stage must beat,
    :func:`check_beats_cv`) and how many scenarios they average (``val_n``: those with a future)."""
    from trajrobust.metrics import constant_velocity, multimodal

    ades, mins, cvs = [], [], []
    with torch.no_grad():
        for _, b in batches(val_set, batch_size, num_scales, device=device):
            p = pred_fn(b, b.hist)
            ok = b.has_fut
            ades.append((p.top() - b.fut).norm(dim=-1).mean(-1)[ok])
            mins.append(multimodal(p.traj, b.fut)["min_ade"][ok])
            cv = constant_velocity(b.hist.double(), b.fut.shape[1], b.dt.double())
            cvs.append((cv - b.fut.double()).norm(dim=-1).mean(-1)[ok])
    n = int(sum(x.numel() for x in ades))
    mean = (lambda xs: float(torch.cat(xs).double().mean()) if n else float("nan"))
    return {"val_ade": mean(ades), "val_min_ade": mean(mins), "val_cv_ade": mean(cvs), "val_n": float(n)}


def val_metrics_fn(ctx: FitContext, predictor_of: Callable[[torch.nn.Module], Any]) -> Callable:
    """:func:`validation_metrics` of a stage's model, for the per-epoch log."""

    def run(model: torch.nn.Module) -> dict[str, float]:
        return validation_metrics(predictor_of(model), ctx.val_set, ctx.preset.eval_batch_size, ctx.num_scales,
                                  ctx.device)
    return run


class DivergedStageError(RuntimeError):
    """A trained stage ends worse than constant velocity on validation: not a model to publish."""


def check_beats_cv(preset: Preset, stage: str, metrics: dict[str, float], log: str | Path = "",
                   warn: Callable[[str], None] = tqdm.write, cached: Path | None = None,
                   what: str = "training stage") -> None:
    """Raise :class:`DivergedStageError` when ``stage`` ends with a validation ADE above constant
    velocity's on the same scenarios, unless the preset opts out (``beat_constant_velocity``). A
    validation split with no future to compare against cannot be judged: that is said, not hidden."""
    ade, cv, n = metrics.get("val_ade"), metrics.get("val_cv_ade"), int(metrics.get("val_n") or 0)
    if ade is None or cv is None or not getattr(preset, "beat_constant_velocity", True):
        return
    if not n:
        warn(f"warning: {what} {stage!r} cannot be judged against constant velocity: no validation scenario has a "
             f"future (check the dataset's splits, --splits)")
        return
    if not math.isfinite(cv):
        raise DivergedStageError(f"{what} {stage!r}: constant velocity's validation ADE is {cv} on {n} scenarios, so "
                                 f"nothing can be judged: the validation split's histories or futures are broken "
                                 f"(bench data inspect)")
    if not (ade <= cv):  # NaN fails too
        ratio = f"{ade / cv:.2f}x" if cv > 0 else "constant velocity is exact here"
        ended = "has" if cached else "ended with"
        raise DivergedStageError(
            f"{what} {stage!r} {ended} validation ADE {ade:.3f} m, worse than constant velocity's "
            f"{cv:.3f} m on the same {n} validation scenarios ({ratio}): the model did not learn, and nothing of it "
            + (f"is published: the cached model {cached} was trained by a run that did not require this (a preset "
               f"with beat_constant_velocity=false, or code from before the check) and is not used; the run fails. "
               f"Delete it and run again to see which stage fails, or "
               if cached else "is published (its final weights were not saved; the run fails). ")
            + f"Try more epochs or another learning "
            f"rate (--set train.epochs=N, --set train.lr=X), check the data (bench data inspect)"
            + (f", or look at the stage's per-epoch log ({log})" if log else ""))

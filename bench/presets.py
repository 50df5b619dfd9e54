"""Presets: every size, width and budget that differs between a CI smoke run and the paper.

``smoke`` runs in seconds (CI), ``quick`` in minutes on two cores, ``paper`` at the paper's scale
(LaneGCN's published widths, full splits, Zhang et al.'s evaluation attack) for a GPU.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

from trajrobust.budgets import CHOSEN_BUDGETS
from trajrobust.datasets.limits import parse_limits_rule
from trajrobust.planning import PlanningRule
from trajrobust.presetfields import (  # noqa: F401 - re-exported: callers import them from here
    AAE_TRAIN_FIELDS,
    BENIGN_TRAIN_FIELDS,
    MODEL_FIELD_DEFAULTS,
    OMITTABLE_TRAIN_FIELDS,
    TRAIN_FIELD_DEFAULTS,
    WEIGHTS_DTYPES,
    compact_train_json,
)


@dataclass(frozen=True)
class ModelConfig:
    width: int = 128  # LaneGCN's n_actor = n_map = 128
    num_scales: int = 6  # pre/suc dilations 1, 2, 4, ..., 32
    num_modes: int = 6
    actor_blocks: tuple[int, ...] = (32, 64, 128)  # FPN channel widths (LaneGCN: 32, 64, 128)
    map_layers: int = 4  # LaneGCN's MapNet has 4 fuse layers
    fusion_layers: int = 2  # A2M/M2A/A2A rounds (LaneGCN: 2)
    a2m_dist_m: float = 7.0
    m2m_dist_m: float = 6.0
    m2a_dist_m: float = 6.0
    a2a_dist_m: float = 100.0
    # (ours) the head regresses per-step displacements summed into positions; False = LaneGCN's
    # direct positions
    cumulative_output: bool = True
    # (ours) weight of LaneGCN's max-margin mode-score loss (LaneGCN: 1.0); the top-1 mode, which
    # every metric uses, is only as good as the scores
    score_weight: float = 3.0
    # (ours as an option; LaneGCN's cls_th = 2.0) the score loss trains on scenarios whose best
    # mode ends within this many metres of the truth: LaneGCN's 2 m suits 3 s at Argoverse's errors;
    # on ApolloScape most scenarios' best mode ends farther (docs/DATA.md, "The predictor on real data").
    # Left out of the JSON (and every run key) at 2.0
    score_dist_m: float = 2.0
    # (ours as an option; LaneGCN: 0) weight of a smooth-L1 term on the highest-scored mode (the one
    # every top-1 metric reads) beside the best-mode term. Left out of the JSON at 0
    top1_weight: float = 0.0
    # (ours) frames whose first-to-last displacement gives the target frame's heading: 5 (ours; a
    # 0.4 s span at 10 Hz) or 2 (LaneGCN's own rule, the last displacement; docs/FRAME.md: as
    # accurate, 1.1-2x as fragile). Left out of the JSON (and every run key) at 5
    frame_frames: int = 5
    # (ours) each actor's raw kinematics (its last and its mean displacement per frame, in metres,
    # in the target's frame) embedded and added to its ActorNet feature: ActorNet's bias-free
    # convolutions under GroupNorm see a history's speed only through normalised features. Tried on
    # ApolloScape's validation split, no better over three seeds (docs/REAL_DATA.md). Left out of
    # the JSON (and every run key) at False
    kinematics_input: bool = False
    # (ours) the precision a trained model's weights are rounded to before they are judged, saved,
    # evaluated and shipped: "float16" halves the shipped weights, and the shipped file is then
    # exactly the model every number measured. Left out of the JSON at float32
    weights_dtype: str = "float32"
    # SSAT head
    z_gauss_dim: int = 16  # (ours) docs/METHOD.md §5
    aae_hidden: int = 128

    def __post_init__(self) -> None:
        if not (self.top1_weight >= 0):
            raise ValueError(f"model.top1_weight must be >= 0, got {self.top1_weight!r}")
        if not (self.score_dist_m > 0):
            raise ValueError(f"model.score_dist_m must be > 0 metres, got {self.score_dist_m!r}")
        if isinstance(self.frame_frames, bool) or not isinstance(self.frame_frames, int) or self.frame_frames < 2:
            raise ValueError(f"model.frame_frames must be a whole number >= 2 (frames of the heading's displacement), "
                             f"got {self.frame_frames!r}")
        if not isinstance(self.kinematics_input, bool):
            raise ValueError(f"model.kinematics_input must be true or false, got {self.kinematics_input!r}")
        if self.weights_dtype not in WEIGHTS_DTYPES:
            raise ValueError(f"model.weights_dtype must be one of {', '.join(WEIGHTS_DTYPES)}, got {self.weights_dtype!r}")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


OPTIMIZERS = ("projected", "zhang")
FEASIBILITY = ("joined", "history")
OVER_LIMITS = ("strict", "exclude", "raise")  # trajrobust.attacks.feasibility.OVER_LIMITS
GRADIENTS = ("autograd", "spsa")


@dataclass(frozen=True)
class AttackBudget:
    """An attack's budget and optimiser (docs/METHOD.md §3; trajrobust.attacks.pgd).

    ``optimizer``: ``"projected"`` (ours, the default: the applied theta x delta becomes the
    stored perturbation after every step, zero / smooth starts, normalised smoothed steps of
    ``step_m`` metres halved on stall) or ``"zhang"`` (Zhang et al.'s literal rule: raw gradient
    times ``step``, box starts, theta only scales what the model sees). ``feasibility``:
    ``"joined"`` (Zhang's: the perturbed history joined to the real future) or ``"history"``
    (ours: the history alone, more permissive).
    """

    iterations: int
    restarts: int
    eps_m: float = 1.0
    step: float = 0.1  # zhang: raw-gradient step, divided by 10 for ade/fde (the attack's step_scale)
    patience: int = 20  # a restart stops when its best has not improved for more than this
    min_grad_sum: float = 0.1  # ... or when sum |grad| falls below this
    sign_gradient: bool = False  # Madry's sign-PGD instead of Zhang's raw gradient (ours)
    subset: int | None = None  # attack a fixed seeded subset of the evaluation split (None = all)
    optimizer: str = "projected"  # (ours) see the class docstring; "zhang" = the literal reference
    feasibility: str = "joined"  # Zhang's rule; "history" = ours, history-only check
    # a benign trace that already breaks the limits (trajrobust.attacks.feasibility): "strict"
    # (Zhang's fixed limits), "exclude" (ours: fixed limits, such scenarios not attacked, counted) or
    # "raise" (ours: each limit raised per scenario to the benign trace's own maximum). Exclusion is
    # a rule of the evaluation's draw: for a train-time attack (a batch has no draw) it acts as "strict"
    over_limits: str = "exclude"
    # projected: first step, metres moved by the most-moved frame (chosen on the synthetic validation
    # split under the p98.7 limits, docs/THREAT_MODEL.md "The attack's optimiser"; per dataset: DATASET_ATTACK)
    step_m: float = 1.0
    halve_after: int = 2  # projected: halve the step after this many iterations without improvement
    smooth_frames: float = 1.875  # projected: length scale (frames) of the step's smoothing; 0 = none
    # (ours, for the audit) where the ascent direction comes from: "autograd" or "spsa" (gradient-free:
    # Spall's simultaneous-perturbation estimate from 2 x spsa_samples forward passes of +-spsa_probe_m)
    gradient: str = "autograd"
    spsa_samples: int = 8
    spsa_probe_m: float = 0.05
    # (ours, for randomised defenses) expectation over transformation: the objective averaged over
    # this many forward passes (Athalye et al. 2018)
    eot_samples: int = 1

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"unknown attack optimizer {self.optimizer!r}; valid: {', '.join(OPTIMIZERS)}")
        if self.over_limits not in OVER_LIMITS:
            raise ValueError(f"unknown over_limits rule {self.over_limits!r}; valid: {', '.join(OVER_LIMITS)}")
        if self.feasibility not in FEASIBILITY:
            raise ValueError(f"unknown feasibility rule {self.feasibility!r}; valid: {', '.join(FEASIBILITY)}")
        if not (self.eps_m > 0):
            raise ValueError(f"attack bound eps_m must be > 0 metres, got {self.eps_m!r}")
        if self.subset is not None and (isinstance(self.subset, bool) or not isinstance(self.subset, int)
                                        or self.subset < 1):
            raise ValueError(f"attack budget subset must be a whole number >= 1 or null (all), got {self.subset!r}")
        if self.restarts < 1 or self.iterations < 0:
            raise ValueError(f"attack budget needs restarts >= 1 and iterations >= 0, got "
                             f"restarts={self.restarts!r}, iterations={self.iterations!r}")
        if self.gradient not in GRADIENTS:
            raise ValueError(f"unknown attack gradient {self.gradient!r}; valid: {', '.join(GRADIENTS)}")
        if self.spsa_samples < 1 or not (self.spsa_probe_m > 0) or self.eot_samples < 1:
            raise ValueError(f"attack budget needs spsa_samples >= 1, spsa_probe_m > 0 and eot_samples >= 1; got "
                             f"{self.spsa_samples!r}, {self.spsa_probe_m!r}, {self.eot_samples!r}")
        if not (self.step_m > 0) or self.halve_after < 1 or self.smooth_frames < 0:
            raise ValueError(f"projected optimiser needs step_m > 0, halve_after >= 1, smooth_frames >= 0; got "
                             f"step_m={self.step_m!r}, halve_after={self.halve_after!r}, "
                             f"smooth_frames={self.smooth_frames!r}")

    def to_json(self) -> dict[str, Any]:
        """The fields, less the audit's fields at their defaults (so every run key stays as it was)."""
        d = asdict(self)
        for name, default in AUDIT_FIELD_DEFAULTS.items():
            if d[name] == default:
                del d[name]
        return d


#: fields added for the audit; left out of a budget's JSON (and run keys) while at these values
AUDIT_FIELD_DEFAULTS: dict[str, Any] = {"gradient": "autograd", "spsa_samples": 8, "spsa_probe_m": 0.05,
                                        "eot_samples": 1}


@dataclass(frozen=True)
class TrainConfig:
    epochs: int
    batch_size: int
    lr: float = 1e-3
    lr_steps: tuple[int, ...] = ()  # epochs at which lr is divided by 10
    weight_decay: float = 0.0
    adv_epochs: int = 2  # adversarial fine-tuning epochs after the benign stage
    aae_benign_epochs: int = 2  # benign fine-tuning of the SSAT AAE head on a trained extractor
    # (ours) every stage that starts from a trained model (adversarial training, augmentation, SSAT's
    # AAE stage) starts at the rate the benign schedule ended at times this factor ...
    finetune_lr_scale: float = 1.0
    # ... and decays within the stage: "cosine" (per step, to 5 % of its start) or "constant"
    finetune_decay: str = "cosine"
    # (ours) SSAT's AAE stage: epochs in which only the new latent layers train (extractor and
    # decoder, both starting from the trained LaneGCN, frozen), before all train jointly
    aae_warmup_epochs: int = 1
    # (ours) every training stage clips the gradient's global norm to this (LaneGCN's code: none)
    grad_clip_norm: float = 10.0
    # (ours) SSAT's AAE stage: the pretrained extractor's start rate is final_lr times this. Its own
    # field, so tuning the adversarial stages' finetune_lr_scale never retrains the AAE stage (each
    # preset sets it to its finetune_lr_scale, the rate the stage had when the two were one field)
    aae_lr_scale: float = 0.25

    def __post_init__(self) -> None:
        if not (self.grad_clip_norm > 0):
            raise ValueError(f"train.grad_clip_norm must be > 0, got {self.grad_clip_norm!r}")
        if self.finetune_decay not in ("cosine", "constant"):
            raise ValueError(f"train.finetune_decay must be 'cosine' or 'constant', not {self.finetune_decay!r}")
        if not (self.finetune_lr_scale > 0):
            raise ValueError(f"train.finetune_lr_scale must be > 0, got {self.finetune_lr_scale!r}")
        if not (self.aae_lr_scale > 0):
            raise ValueError(f"train.aae_lr_scale must be > 0, got {self.aae_lr_scale!r}")

    @property
    def final_lr(self) -> float:
        """The rate the benign schedule ends at (lr divided by 10 at each step before the last epoch)."""
        return float(self.lr) * 0.1 ** sum(1 for s in self.lr_steps if s < self.epochs)

    @property
    def finetune_lr(self) -> float:
        """Start rate of every fine-tuning stage: ``final_lr * finetune_lr_scale``."""
        return self.final_lr * float(self.finetune_lr_scale)

    @property
    def aae_lr(self) -> float:
        """Start rate of the pretrained extractor in SSAT's AAE stage: ``final_lr * aae_lr_scale``."""
        return self.final_lr * float(self.aae_lr_scale)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Preset:
    name: str
    sizes: dict[str, int | None]  # scenarios per split (None = the whole split)
    model: ModelConfig
    train: TrainConfig
    eval_attack: AttackBudget
    train_attack: AttackBudget
    eval_batch_size: int = 64
    torch_threads: int = 1  # part of the model key on a CPU (runkey.RunSpec.compute)
    label_fraction: float = 1.0
    # passed to the dataset (DatasetOptions.extra): e.g. the synthetic world's lane crop radius and
    # segment length, which set the lane-graph size and so most of the model's cost
    dataset_options: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    # lane invasion / off-road rule of the evaluation (trajrobust.planning; ours)
    planning: PlanningRule = field(default_factory=PlanningRule)
    # physical limits (trajrobust.datasets.limits): "reference" = a dataset's published limits where
    # it declares them (ApolloScape: Zhang et al.'s constants), else the p98.7 rule over the whole
    # training split; "p<N>" = the N-th percentile, computed; "max" = the maximum (the old rule)
    limits: str = "reference"
    # every test attack is evaluated under each of these settings (trajrobust.settings): "default"
    # (the projected optimiser) and "paper" (Zhang et al.'s optimiser, fixed limits)
    eval_settings: tuple[str, ...] = ("default", "paper")
    # the projected optimiser's settings chosen on each dataset's validation split (README, "The
    # attack's optimiser"): dataset -> AttackBudget fields, applied to eval_attack and train_attack
    # before any --set override (trajrobust.settings.for_dataset)
    dataset_attack: dict[str, dict[str, Any]] = field(default_factory=lambda: dict(DATASET_ATTACK))
    # every trained stage (and every model a run uses) must end with a validation ADE at most
    # constant velocity's, or the run fails (trajrobust.train.check_beats_cv; smoke opts out). Not in
    # the model key; in the result key where it differs from the named preset's own
    beat_constant_velocity: bool = True
    # each defense's training budget chosen on validation, per dataset (trajrobust.budgets,
    # docs/BUDGETS.md): dataset -> defense -> {"set": [...], "options": {...}}; out of every key
    # as a table (each defense's spec holds its own resolved budget)
    defense_budgets: dict[str, dict[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        parse_limits_rule(self.limits)  # a bad rule fails when the preset is made, naming the forms
        valid = ("default", "paper")  # trajrobust.settings.EVAL_SETTINGS (which imports this module)
        if not self.eval_settings or self.eval_settings[0] != "default" or any(
                s not in valid for s in self.eval_settings) or len(set(self.eval_settings)) != len(self.eval_settings):
            raise ValueError(f"eval_settings must start with 'default' and name each of {', '.join(valid)} at "
                             f"most once, got {list(self.eval_settings)!r}")

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        for name, default in MODEL_FIELD_DEFAULTS.items():  # fields added later: earlier keys unchanged
            if d["model"].get(name) == default:
                del d["model"][name]
        d["train"] = compact_train_json(d["train"])
        d.pop("defense_budgets")  # each defense's spec holds its resolved budget (Runner.preset_for)
        # the default rule stays out of the resolved preset (and so out of every run key and logged
        # spec): runs made before the rule existed keep their keys; a changed rule gets new ones
        named = PRESETS.get(self.name)
        if self.beat_constant_velocity == (named.beat_constant_velocity if named else True):
            d.pop("beat_constant_velocity")  # kept only where it differs from the named preset's (keyed then)
        if self.planning == PlanningRule():
            d.pop("planning")
        else:
            d["planning"] = self.planning.to_json()
        return d

    def with_overrides(self, **kw: Any) -> "Preset":
        return replace(self, **kw)


#: the projected optimiser's settings per dataset where they differ from AttackBudget's defaults
#: (which were chosen on the synthetic world's validation split); chosen on the dataset's own
#: validation split with scripts/tune_attack.py (docs/THREAT_MODEL.md, "The attack's optimiser")
DATASET_ATTACK: dict[str, dict[str, Any]] = {"apolloscape": {"smooth_frames": 0.625, "step_m": 0.5}}

#: the train-time attack perturbs every training sample: a sample whose benign trace breaks the
#: limits is attacked under limits raised to its own maxima, where the evaluation leaves it out
#: (docs/THREAT_MODEL.md, "Physical limits"); under fixed limits adversarial training would see 70 % of the
#: synthetic samples unperturbed
TRAIN_OVER_LIMITS = "raise"

#: chosen on validation (docs/FINETUNING.md, "Fine-tuning schedules") as a 5e-6 start: x 0.5 of lr 1e-3's end
FINETUNE_SCALE_QUICK = 0.5
#: real keeps the benign schedule its predictor settings were chosen with (quick's, before lr 1e-3)
TRAIN_REAL = TrainConfig(epochs=16, batch_size=32, lr=2e-3, lr_steps=(10, 14), adv_epochs=1, aae_benign_epochs=10,
                         finetune_lr_scale=0.25, aae_lr_scale=0.25)
#: SSAT's benign AAE stage at quick: 5 epochs left the new latent layers short of trained on some
#: seeds (validation ADE 3.7 m vs 1.2 for original on seed 1); 10 brought every seed within 1.15x
#: (docs/FINETUNING.md, "SSAT's AAE stage")
AAE_EPOCHS_QUICK = 10
#: adversarial fine-tuning epochs at quick: the largest of {1, 2} that keeps every adversarially
#: trained model within 1.25x Original's benign ADE on validation (2 epochs of longitudinal
#: training cost the SSAT family 1.6-1.8x; docs/FINETUNING.md, "Adversarial fine-tuning epochs")
ADV_EPOCHS_QUICK = 1

SMOKE = Preset(
    name="smoke",
    sizes={"train": 96, "val": 24, "test": 24},
    model=ModelConfig(width=16, num_scales=3, actor_blocks=(8, 16), map_layers=1, fusion_layers=1,
                      z_gauss_dim=4, aae_hidden=16, weights_dtype="float16"),
    train=TrainConfig(epochs=2, batch_size=16, lr=2e-3, adv_epochs=1, aae_benign_epochs=1, finetune_lr_scale=0.25,
                      aae_warmup_epochs=0),
    eval_attack=AttackBudget(iterations=5, restarts=2, subset=16),
    train_attack=AttackBudget(iterations=2, restarts=1, over_limits=TRAIN_OVER_LIMITS),
    eval_batch_size=32, torch_threads=1,
    dataset_options={"lane_radius_m": 40.0, "segment_m": 4.0, "max_neighbours": 8},
    beat_constant_velocity=False,  # seconds of training: not meant to beat constant velocity
)

QUICK = Preset(
    name="quick",
    sizes={"train": 2400, "val": 200, "test": 300},
    # top1_weight 1 (as at real) and lr 1e-3: the lowest 3-seed mean validation ADE of the
    # configurations tried (results/quick/tuning_predictor.md: 1.004 +- 0.005 m against 1.869 +- 0.332
    # for LaneGCN's loss at 2e-3, whose scores picked a wrong mode; docs/DETERMINISM.md §4)
    model=ModelConfig(width=32, num_scales=4, actor_blocks=(16, 32), map_layers=2, fusion_layers=1,
                      z_gauss_dim=16, aae_hidden=64, top1_weight=1.0, weights_dtype="float16"),
    train=TrainConfig(epochs=16, batch_size=32, lr=1e-3, lr_steps=(10, 14), adv_epochs=ADV_EPOCHS_QUICK,
                      aae_benign_epochs=AAE_EPOCHS_QUICK, finetune_lr_scale=FINETUNE_SCALE_QUICK,
                      aae_lr_scale=FINETUNE_SCALE_QUICK),
    eval_attack=AttackBudget(iterations=20, restarts=2, subset=80),
    train_attack=AttackBudget(iterations=3, restarts=1, over_limits=TRAIN_OVER_LIMITS),
    # one thread: bit-identical weights in any process under any load (two threads trained three
    # different models when the cores were busy) and, with one matrix worker per core, 1.6x the
    # throughput (docs/DETERMINISM.md)
    eval_batch_size=80, torch_threads=1,
    dataset_options={"lane_radius_m": 40.0, "segment_m": 4.0, "max_neighbours": 10},
    defense_budgets=CHOSEN_BUDGETS["quick"],  # chosen on the synthetic world's validation split (docs/BUDGETS.md)
)

PAPER = Preset(
    name="paper",
    sizes={"train": None, "val": None, "test": None},
    model=ModelConfig(),  # LaneGCN's published widths
    train=TrainConfig(epochs=36, batch_size=32, lr=1e-3, lr_steps=(32,), adv_epochs=6, aae_benign_epochs=6,
                      finetune_lr_scale=1.0, aae_lr_scale=1.0),  # starts at 1e-4, the rate its benign schedule ends at
    eval_attack=AttackBudget(iterations=100, restarts=10, subset=2000),  # Zhang et al.'s settings
    train_attack=AttackBudget(iterations=10, restarts=1, over_limits=TRAIN_OVER_LIMITS),
    eval_batch_size=64, torch_threads=8,
    extra={"synthetic_sizes": {"train": 40000, "val": 4000, "test": 4000}},
)

#: real data on two cores (ApolloScape: docs/DATA.md, "The benchmark on real data"): quick's widths and
#: schedules, the whole splits, 400 attacked test scenarios per seed; the model's settings were
#: chosen on ApolloScape's validation split (scripts/tune_predictor.py, results/apolloscape/README.md)
REAL = Preset(
    name="real",
    sizes={"train": None, "val": None, "test": None},
    # score weight 10 and a smooth-L1 term on the top-scored mode (top1_weight 1): the lowest mean
    # validation ADE over three seeds of the configurations tried on ApolloScape (2.28 m against
    # score weight 10 alone 2.43, whose seeds spread 2.23-2.63; docs/REAL_DATA.md, "The predictor")
    model=replace(QUICK.model, score_weight=10.0, top1_weight=1.0),
    train=TRAIN_REAL,
    eval_attack=replace(QUICK.eval_attack, subset=400),
    train_attack=QUICK.train_attack,
    eval_batch_size=200, torch_threads=1,
    dataset_options=QUICK.dataset_options,
    # generated, not read: on the synthetic world this preset is quick's sizes
    extra={"synthetic_sizes": dict(QUICK.sizes)},
    defense_budgets=CHOSEN_BUDGETS["real"],  # chosen on ApolloScape's validation split (docs/BUDGETS.md)
)

PRESETS: dict[str, Preset] = {p.name: p for p in (SMOKE, QUICK, REAL, PAPER)}
#: the presets this package defines (plugins may add to PRESETS)
BUILTIN_PRESETS: tuple[str, ...] = tuple(PRESETS)


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")
    return PRESETS[name]


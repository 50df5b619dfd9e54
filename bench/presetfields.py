"""Which preset fields a run key holds: fields added after runs were published are left out at the
values that reproduce what came before them (so every earlier key holds), and each training stage
keys only the train fields it reads (:func:`trajrobust.runkey.keyed_train`)."""

from __future__ import annotations

from typing import Any

#: ModelConfig.weights_dtype's choices (trajrobust.checkpoint.round_weights)
WEIGHTS_DTYPES: tuple[str, ...] = ("float32", "float16", "bfloat16")

#: model fields added after runs were published: left out of the resolved preset (and so of every
#: run key) while at these values
MODEL_FIELD_DEFAULTS: dict[str, Any] = {"frame_frames": 5, "score_dist_m": 2.0, "top1_weight": 0.0,
                                        "kinematics_input": False, "weights_dtype": "float32"}
#: the same for TrainConfig's later fields
TRAIN_FIELD_DEFAULTS: dict[str, Any] = {"grad_clip_norm": 10.0}
#: every field a train block may leave out (the above, and aae_lr_scale where it equals
#: finetune_lr_scale: the AAE stage's rate was that field's until it got its own)
OMITTABLE_TRAIN_FIELDS: frozenset[str] = frozenset({*TRAIN_FIELD_DEFAULTS, "aae_lr_scale"})


def compact_train_json(train: dict[str, Any]) -> dict[str, Any]:
    """A train block as resolved presets and run keys hold it: later-added fields left out at the
    values that reproduce what came before them, so every earlier key holds."""
    out = {k: v for k, v in train.items() if not (k in TRAIN_FIELD_DEFAULTS and v == TRAIN_FIELD_DEFAULTS[k])}
    if "aae_lr_scale" in out and out["aae_lr_scale"] == out.get("finetune_lr_scale"):
        del out["aae_lr_scale"]
    return out

#: the TrainConfig fields benign training from scratch reads (Original and every defense trained
#: like it): a stage's model key holds only the fields it reads (trajrobust.runkey.keyed_train)
BENIGN_TRAIN_FIELDS: tuple[str, ...] = ("epochs", "batch_size", "lr", "lr_steps", "weight_decay", "grad_clip_norm")
#: ... and SSAT's benign AAE stage, which starts from Original
AAE_TRAIN_FIELDS: tuple[str, ...] = BENIGN_TRAIN_FIELDS + ("aae_benign_epochs", "aae_warmup_epochs", "aae_lr_scale",
                                                           "finetune_decay")

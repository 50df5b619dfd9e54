"""Imports the built-in defenses so their decorators register them."""

from trajrobust.defenses import (  # noqa: F401
    data_aug, heuristic_aug, mixup_ssat, original, ssat, ssat_benign, standard_at, test_smoothing,
    train_smoothing, unsup_ssat,
)

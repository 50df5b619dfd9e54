"""Imported by the model registry: each built-in predictor registers itself on import."""

from trajrobust.model import lanegcn  # noqa: F401  (lanegcn)
from trajrobust.model import trajectron  # noqa: F401  (trajectron)

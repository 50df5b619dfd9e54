"""Imports the built-in datasets so their decorators register them."""

from trajrobust.datasets import synthetic  # noqa: F401
from trajrobust.datasets import argoverse1, argoverse2, apolloscape  # noqa: F401

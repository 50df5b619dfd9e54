"""Imports the built-in datasets so their decorators register them."""

from trajrobust.datasets import synthetic  # noqa: F401

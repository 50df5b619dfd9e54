"""Imports the built-in datasets so their decorators register them."""

from trajrobust.datasets import (  # noqa: F401
    apolloscape,
    argoverse1,
    argoverse2,
    synthetic,  # noqa: F401
)

"""Imports the built-in attacks so their decorators register them (docs/METHOD.md §3).

The paper's three are ``ade``, ``lateral``, ``longitudinal``; ``fde``, ``lateral-left`` and
``longitudinal-back`` are extra. ``all`` and ``none`` are command-line words, not attacks.
"""

from trajrobust.attacks import ade, fde, lateral, lateral_left, longitudinal, longitudinal_back  # noqa: F401

"""Unsup-SSAT: SSAT's distribution regularisation without labels (the paper's ablation,
Tables 3-5): the same network, discriminators and adversarial training, no L_semi and no flip
re-weighting. It starts from the benign AAE model shared with SSAT (the paper's "without AT"
columns are identical for both); ``--option label_free_benign=true`` uses a label-free one.
"""

from __future__ import annotations

from trajrobust.api import register_defense
from trajrobust.defenses import papers as PAPERS
from trajrobust.defenses.ssat import SSAT


@register_defense
class UnsupSSAT(SSAT):
    """SSAT without the semi-supervised loss. ``--defense unsup-ssat``."""

    name = "unsup-ssat"
    label = "Unsup-SSAT"
    paper = PAPERS.SSAT
    paper_order = 8
    uses_labels = False
    in_table2 = False
    in_at_tables = True
    semi = False

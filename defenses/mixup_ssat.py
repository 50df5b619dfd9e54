"""Mixup-SSAT: SSAT trained on MixUp of adversarial and benign histories (the paper's
"Mixup-SSAT", mixup ratio 2; docs/METHOD.md §5 for our reading).

Default reading (ours): x = lambda * x_adv + (1 - lambda) * x_benign with lambda ~ Beta(a, a),
a = the mixup ratio (2), per sample, on the samples whose attack succeeded; the target is the
true future (map, neighbours and future are shared, so this is training on lambda * delta).
The other reading, a batch of r adversarial to 1 benign sample: ``--option mixup=ratio``.
"""

from __future__ import annotations

from trajrobust.api import register_defense
from trajrobust.defenses import papers as PAPERS
from trajrobust.defenses.ssat import SSAT


@register_defense
class MixupSSAT(SSAT):
    """SSAT on MixUp of adversarial and benign histories. ``--defense mixup-ssat``."""

    name = "mixup-ssat"
    label = "Mixup-SSAT"
    paper = PAPERS.SSAT
    paper_order = 7
    in_at_tables = False
    mixup = "input"

"""Attacks on the target's observed history (installed as ``trajrobust.attacks``)."""

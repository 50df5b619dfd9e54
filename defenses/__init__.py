"""Defenses: how a model is trained and run (installed as ``trajrobust.defenses``)."""

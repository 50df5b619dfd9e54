"""Datasets: the shared scenario structure, caching, and the built-in adapters.

Installed as ``trajrobust.datasets`` (never a bare ``datasets``, which is Hugging Face's).
"""

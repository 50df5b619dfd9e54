"""trajrobust: a reproducible benchmark of adversarial robustness for trajectory prediction.

Import names: ``trajrobust`` (this folder, ``bench/`` in the repository), ``trajrobust.attacks``,
``trajrobust.defenses`` and ``trajrobust.datasets``. The plugin API is :mod:`trajrobust.api`.
"""

__version__ = "0.1.0"

# before anything imports torch or numpy: their kernels held to one instruction set (kernels.py)
from trajrobust import kernels as _kernels  # noqa: E402

_kernels.pin()

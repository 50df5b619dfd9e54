"""The embedded synthetic world (docs/METHOD.md §6): importing this package registers the
``synthetic`` dataset (:class:`~trajrobust.datasets.synthetic.dataset.SyntheticDataset`)."""

from trajrobust.datasets.synthetic.dataset import SyntheticDataset

__all__ = ["SyntheticDataset"]

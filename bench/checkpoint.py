"""Checkpoints: safe formats only, written atomically, keyed by the run key.

Final weights are safetensors (``model.safetensors`` + ``model.json``). Per-epoch training state
(weights, optimiser, epoch) is a ``torch.save`` dict of tensors and numbers, read back with
``torch.load(weights_only=True)``, so a tampered file cannot run code.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from trajrobust.io import atomic_write_bytes, atomic_write_json


def save_weights(model: torch.nn.Module, path: Path, meta: dict[str, Any] | None = None) -> None:
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    atomic_write_bytes(path, st_save(state))
    if meta is not None:
        atomic_write_json(path.with_suffix(".json"), meta)


def load_weights(model: torch.nn.Module, path: Path, device: torch.device | str = "cpu") -> torch.nn.Module:
    state = st_load(Path(path).read_bytes())
    model.load_state_dict(state)
    return model.to(device)


def weights_meta(path: Path) -> dict[str, Any]:
    p = Path(path).with_suffix(".json")
    return json.loads(p.read_text()) if p.exists() else {}


def save_state(path: Path, state: dict[str, Any]) -> None:
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_state(path: Path, device: torch.device | str = "cpu") -> dict[str, Any]:
    return torch.load(path, map_location=device, weights_only=True)

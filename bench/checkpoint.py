"""Checkpoints: safe formats only, written atomically, keyed by the run key.

Final weights are safetensors (``model.safetensors`` + ``model.json``). Per-epoch training state
(weights, optimiser, epoch) is a ``torch.save`` dict of tensors and numbers, read back with
``torch.load(weights_only=True)``, so a tampered file cannot run code.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path
from typing import Any, Callable

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from trajrobust.io import atomic_write_bytes, atomic_write_json


def round_weights(model: torch.nn.Module, dtype: str) -> torch.nn.Module:
    """Round every floating parameter and buffer to ``dtype``'s precision, in place (the tensors
    keep their own dtype): the model that is then evaluated is exactly the one a file in
    ``dtype`` holds (ModelConfig.weights_dtype)."""
    target = getattr(torch, dtype)
    with torch.no_grad():
        for t in model.state_dict().values():
            if t.is_floating_point() and t.dtype != target:
                t.copy_(t.to(target).to(t.dtype))
    return model


def save_weights(model: torch.nn.Module, path: Path, meta: dict[str, Any] | None = None,
                 dtype: str | None = None) -> None:
    """``path`` (safetensors; floating tensors stored as ``dtype`` where given, which the caller
    rounded them to: no information is lost) and, with ``meta``, ``path.json`` holding it and the
    file's sha256."""
    target = getattr(torch, dtype) if dtype else None
    state = {k: (v.to(target) if target is not None and v.is_floating_point() else v).detach().cpu().contiguous()
             for k, v in model.state_dict().items()}
    data = st_save(state)
    atomic_write_bytes(path, data)
    if meta is not None:
        atomic_write_json(path.with_suffix(".json"), {**meta, "sha256": hashlib.sha256(data).hexdigest()})


class CorruptCheckpoint(ValueError):
    """A weights file that cannot be read, does not fit the model, or holds NaN or infinite values."""


def load_weights(model: torch.nn.Module, path: Path, device: torch.device | str = "cpu") -> torch.nn.Module:
    """Load ``path`` into ``model``; :class:`CorruptCheckpoint` (naming the file and what is wrong)
    for a truncated or garbled file, one of other shapes, or non-finite values (a flipped bit)."""
    path = Path(path)
    data = path.read_bytes()
    digest = weights_meta(path).get("sha256")
    if digest is not None and hashlib.sha256(data).hexdigest() != digest:
        raise CorruptCheckpoint(f"{path}: its sha256 differs from the one in {path.with_suffix('.json').name} "
                                f"(the file changed after it was written)")
    try:
        state = st_load(data)
        model.load_state_dict(state)
    except Exception as exc:  # safetensors' own error type is not a ValueError
        first = (str(exc).strip().splitlines() or [""])[0][:200]
        raise CorruptCheckpoint(f"{path}: unreadable or not this model's weights ({type(exc).__name__}: {first})") from None
    bad = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise CorruptCheckpoint(f"{path}: non-finite values in {len(bad)} tensor(s), first {bad[0]!r}")
    return model.to(device)


def load_or_discard(model: torch.nn.Module, path: Path, device: torch.device | str = "cpu",
                    warn: Callable[[str], None] = print) -> bool:
    """Load ``path`` if it exists and is sound (True); a corrupt one is moved aside to
    ``<name>.corrupt`` with a warning, so the caller trains it again (False)."""
    path = Path(path)
    if not path.exists():
        return False
    try:
        load_weights(model, path, device)
        return True
    except CorruptCheckpoint as exc:
        aside = path.with_name(path.name + ".corrupt")
        path.replace(aside)
        warn(f"trajrobust: {exc}; moved it to {aside.name} and training it again")
        return False


def weights_meta(path: Path) -> dict[str, Any]:
    p = Path(path).with_suffix(".json")
    try:
        return json.loads(p.read_text()) if p.exists() else {}
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CorruptCheckpoint(f"{p}: not JSON ({exc})") from None


def save_state(path: Path, state: dict[str, Any]) -> None:
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_state(path: Path, device: torch.device | str = "cpu") -> dict[str, Any]:
    return torch.load(path, map_location=device, weights_only=True)

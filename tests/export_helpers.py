"""Doctoring a run export in a test: its manifest's hashes recomputed, so that the export opens (a
doctored export, not a corrupted one) and the check under test is the one that must find it."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

#: the manifest's maps of side runs' records files (trajrobust.store.side_records)
RECORD_MAPS = ("audit_records", "certify_records")


def rehash(export: Path, drop: tuple[str, ...] = ()) -> None:
    """The manifest's hashes recomputed, the files in ``drop`` removed (and the records maps' entries
    that name them, a map left empty with them)."""
    manifest = json.loads((export / "manifest.json").read_text())
    for name in drop:
        (export / name).unlink()
        manifest["files"].pop(name)
        for key in RECORD_MAPS:
            manifest[key] = {k: v for k, v in manifest.get(key, {}).items() if v != name}
    for key in RECORD_MAPS:
        if not manifest.get(key):
            manifest.pop(key, None)
    manifest["files"] = {name: hashlib.sha256((export / name).read_bytes()).hexdigest() for name in manifest["files"]}
    (export / "manifest.json").write_text(json.dumps(manifest))

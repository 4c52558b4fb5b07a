"""One home for the studies that write a list of per-model entries (quantize, monitor): a run
over some models replaces their entries in the file and keeps the others'."""
from __future__ import annotations

import json
from pathlib import Path


def update(path, entries: list[dict]) -> list[dict]:
    """Merge `entries` (each with a "model" key) into the JSON list at `path`; returns it, sorted by model."""
    path = Path(path)
    merged = {r["model"]: r for r in (json.loads(path.read_text()) if path.exists() else [])}
    merged.update({r["model"]: r for r in entries})
    out = [merged[k] for k in sorted(merged)]
    path.write_text(json.dumps(out, indent=1))
    return out

"""Models and checkpoints on disk: safetensors for tensors, JSON for the rest, never pickle.

Every file is written atomically (temporary file, flush, fsync, rename), and the JSON half
records the SHA-256 of its tensor half, so a kill at any instant leaves the previous good pair
readable and a truncated or altered file is refused with one line.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from ascent.errors import AscentError

__all__ = ["atomic_write", "save_tensors", "load_tensors", "FORMAT_VERSION"]

FORMAT_VERSION = 1


def atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def save_tensors(stem: Path, tensors: dict[str, torch.Tensor], meta: dict[str, Any], kind: str) -> None:
    """Write ``stem.safetensors`` then ``stem.json`` (the JSON, written last, commits the pair)."""
    blob = st_save({k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()})
    atomic_write(stem.with_suffix(".safetensors"), blob)
    header = {"format": f"ascent-{kind}", "version": FORMAT_VERSION, "sha256": hashlib.sha256(blob).hexdigest(), **meta}
    atomic_write(stem.with_suffix(".json"), json.dumps(header, indent=1).encode())


def load_tensors(stem: Path, kind: str) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read a pair written by ``save_tensors``; AscentError on anything missing, altered or foreign."""
    jpath, tpath = stem.with_suffix(".json"), stem.with_suffix(".safetensors")
    if not jpath.exists() or not tpath.exists():
        raise AscentError(f"no {kind} at {stem} (expected {jpath.name} and {tpath.name})")
    try:
        meta = json.loads(jpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise AscentError(f"{jpath} is not valid JSON (truncated or altered); restore it or retrain") from None
    if not isinstance(meta, dict) or meta.get("format") != f"ascent-{kind}":
        raise AscentError(f"{jpath} is not an ascent {kind} file")
    if meta.get("version") != FORMAT_VERSION:
        raise AscentError(
            f"{jpath} has format version {meta.get('version')}; this ascent reads version {FORMAT_VERSION}"
        )
    blob = tpath.read_bytes()
    if hashlib.sha256(blob).hexdigest() != meta.get("sha256"):
        raise AscentError(f"{tpath} does not match its checksum in {jpath.name} (truncated or altered)")
    try:
        tensors = st_load(blob)
    except (SafetensorError, Exception) as e:  # noqa: BLE001 - any parse failure is the same user problem
        raise AscentError(f"{tpath} cannot be read as safetensors: {e}") from None
    return tensors, meta


def flatten_state(prefix: str, obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    """Move every tensor of a nested state dict into ``tensors``; return the JSON-able rest."""
    if isinstance(obj, torch.Tensor):
        key = f"{prefix}"
        tensors[key] = obj
        return {"__tensor__": key}
    if isinstance(obj, dict):
        return {"__dict__": [[_key(k), flatten_state(f"{prefix}.{k}", v, tensors)] for k, v in obj.items()]}
    if isinstance(obj, (list, tuple)):
        return {"__list__": [flatten_state(f"{prefix}.{i}", v, tensors) for i, v in enumerate(obj)], "tuple": isinstance(obj, tuple)}
    return obj


def _key(k: Any) -> Any:
    return {"int": k} if isinstance(k, int) else k


def unflatten_state(obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, dict) and "__tensor__" in obj:
        return tensors[obj["__tensor__"]]
    if isinstance(obj, dict) and "__dict__" in obj:
        return {(k["int"] if isinstance(k, dict) else k): unflatten_state(v, tensors) for k, v in obj["__dict__"]}
    if isinstance(obj, dict) and "__list__" in obj:
        items = [unflatten_state(v, tensors) for v in obj["__list__"]]
        return tuple(items) if obj.get("tuple") else items
    return obj

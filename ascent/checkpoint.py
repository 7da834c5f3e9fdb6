"""Models and checkpoints on disk: safetensors, never pickle.

Each is one ``.safetensors`` file whose header carries the JSON metadata (format, version,
config, counters, RNG states, ...) and a SHA-256 of every tensor's bytes. One file means one
atomic rename (temporary file, flush, fsync, rename): a kill at any instant leaves the previous
good version readable, and a truncated, altered or foreign file is refused with one line.
A ``.json`` copy of the metadata is written beside it for people to read; loading ignores it.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
from pathlib import Path
from typing import Any

import torch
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


def _digest(tensors: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for key in sorted(tensors):
        t = tensors[key].detach().cpu().contiguous()
        h.update(f"{key}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def save_tensors(stem: Path, tensors: dict[str, torch.Tensor], meta: dict[str, Any], kind: str) -> None:
    """Write ``stem.safetensors`` (tensors + metadata, atomically) and a readable ``stem.json``."""
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()}
    header = {"format": f"ascent-{kind}", "version": FORMAT_VERSION, "sha256": _digest(tensors), **meta}
    text = json.dumps(header, indent=1)
    atomic_write(stem.with_suffix(".safetensors"), st_save(tensors, metadata={"ascent": text}))
    atomic_write(stem.with_suffix(".json"), text.encode())


def _read_metadata(blob: bytes, path: Path) -> dict[str, Any]:
    if len(blob) < 8:
        raise AscentError(f"{path} is truncated ({len(blob)} bytes); restore it or retrain")
    (n,) = struct.unpack("<Q", blob[:8])
    if n > len(blob) - 8:
        raise AscentError(f"{path} is truncated (its header says {n} bytes); restore it or retrain")
    try:
        header = json.loads(blob[8 : 8 + n])
        return json.loads(header["__metadata__"]["ascent"])
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        raise AscentError(f"{path} is not an ascent file (no ascent metadata in its header)") from None


def load_tensors(stem: Path, kind: str) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read a file written by ``save_tensors``; AscentError on anything missing, altered or foreign."""
    path = stem.with_suffix(".safetensors")
    if not path.exists():
        raise AscentError(f"no {kind} at {path}")
    blob = path.read_bytes()
    meta = _read_metadata(blob, path)
    if not isinstance(meta, dict) or meta.get("format") != f"ascent-{kind}":
        raise AscentError(f"{path} is not an ascent {kind} (format {meta.get('format')!r})")
    if meta.get("version") != FORMAT_VERSION:
        raise AscentError(
            f"{path} has format version {meta.get('version')}; this ascent reads version {FORMAT_VERSION}"
        )
    try:
        tensors = st_load(blob)
    except Exception as e:  # noqa: BLE001 - any parse failure is the same user problem
        raise AscentError(f"{path} cannot be read as safetensors ({e}); restore it or retrain") from None
    if _digest(tensors) != meta.get("sha256"):
        raise AscentError(f"{path} does not match its checksum (truncated or altered); restore it or retrain")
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

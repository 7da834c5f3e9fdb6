"""Models and checkpoints on disk: safetensors, never pickle.

Each is one ``.safetensors`` file whose header carries the JSON metadata (format, version,
config, counters, RNG states, ...) and a SHA-256 of every tensor's bytes. One file means one
atomic rename (temporary file, flush, fsync, rename): a kill at any instant leaves the previous
good version readable, and a truncated, altered or foreign file is refused with one line.
A ``.json`` copy of the metadata is written beside it for people to read; loading ignores it.
"""

from __future__ import annotations

import csv
import hashlib
import json
import random
import struct
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from ascent.errors import AscentError
from ascent.files import atomic_write

__all__ = ["atomic_write", "save_tensors", "load_tensors", "FORMAT_VERSION", "Counters", "save_model", "best_evaluation",
           "save_checkpoint", "restore", "tidy_after_kill"]

FORMAT_VERSION = 1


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


def tidy_after_kill(run_dir: Path, kind: str) -> None:
    """What a kill inside ``save_tensors`` or ``atomic_write`` leaves for a resume to mend, with the
    run's lock held: the temporary ``.NAME.tmp`` files, and a ``checkpoint.json`` (or a
    ``best_model.json``) one version behind its ``.safetensors`` (or absent), rewritten from it.
    Reads the headers only: the caller has loaded, and so checked, the checkpoint already."""
    from ascent.rundir import remove_temporary_files

    remove_temporary_files(run_dir)
    _mend_json_copy(run_dir / "checkpoint.safetensors", kind)
    if (run_dir / "best_model.safetensors").exists():
        _mend_json_copy(run_dir / "best_model.safetensors", "model")


def _mend_json_copy(path: Path, kind: str) -> None:
    with open(path, "rb") as f:
        head = f.read(8)
        blob = head + f.read(struct.unpack("<Q", head)[0] if len(head) == 8 else 0)
    meta = _read_metadata(blob, path)
    if meta.get("format") != f"ascent-{kind}":
        raise AscentError(f"{path} is not an ascent {kind} (format {meta.get('format')!r})")
    text = json.dumps(meta, indent=1).encode()
    copy = path.with_suffix(".json")
    if not copy.exists() or copy.read_bytes() != text:
        atomic_write(copy, text)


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


# --- a run's model and its exact-resume checkpoint ------------------------------------------------


@dataclass
class Counters:
    """How far a run has come; checkpointed, so a resumed run continues the count."""

    steps: int = 0
    episodes: int = 0
    updates: int = 0
    train_seconds: float = 0.0
    finished: str = ""  # why the run ended, once it has; "" while it can go on


def read_counters(run_dir: Path) -> Counters:
    """The counters of ``run_dir``'s checkpoint (checked as ``restore`` checks them)."""
    _, meta = load_tensors(run_dir / "checkpoint", "checkpoint")
    return _counters(meta, run_dir)


def _counters(meta: dict[str, Any], run_dir: Path) -> Counters:
    raw = meta.get("counters")
    if not isinstance(raw, dict):
        raise AscentError(f"checkpoint in {run_dir} has no counters; it is damaged; start the run afresh")
    kinds = {"steps": int, "episodes": int, "updates": int, "train_seconds": float, "finished": str}
    values: dict[str, Any] = {}
    for key, kind in kinds.items():
        v = raw.get(key, "" if kind is str else None)
        ok = (isinstance(v, str) if kind is str else
              isinstance(v, (int, float)) and not isinstance(v, bool) and (kind is float or float(v).is_integer())
              and v >= 0)
        if not ok:
            raise AscentError(f"checkpoint in {run_dir} has a bad counters.{key} ({v!r}); it is damaged")
        values[key] = kind(v)
    return Counters(**values)


def _bad_checkpoint(tensors: dict[str, torch.Tensor], meta: dict[str, Any], counters: Counters, policy: Any,
                    run_dir: Path) -> str:
    """What is wrong with a checkpoint's fields (type, range, presence), or ""."""
    from ascent.logging import read_csv

    rows = meta.get("rows")
    if not isinstance(rows, dict) or rows.get("episodes") != counters.episodes or rows.get("updates") != counters.updates:
        return f"rows {rows!r} do not match counters episodes={counters.episodes}, updates={counters.updates}"
    for name, wanted in (("episodes.csv", counters.episodes), ("updates.csv", counters.updates)):
        have = len(next(iter(read_csv(run_dir / name).values()), [])) if (run_dir / name).exists() else 0
        if name == "episodes.csv" and have < wanted:
            return f"{name} has {have} rows where the checkpoint counts {wanted}"
    state = policy.state_dict()
    for key, want in state.items():
        got = tensors.get(f"policy.{key}")
        if got is None or got.dtype != want.dtype or got.shape != want.shape:
            what = "missing" if got is None else f"{got.dtype} {tuple(got.shape)}"
            return f"policy.{key} is {what}, expected {want.dtype} {tuple(want.shape)}"
    param_dtype = next(iter(policy.parameters())).dtype
    for key, t in tensors.items():
        if key.startswith("opt.") and t.dtype != param_dtype:
            return f"{key} is {t.dtype}, expected {param_dtype}"
    rng = tensors.get("rng.torch")
    if rng is None or rng.dtype != torch.uint8 or rng.dim() != 1:
        return "no torch RNG state"
    r = meta.get("rng")
    ok = (isinstance(r, dict) and isinstance(r.get("numpy"), list) and len(r["numpy"]) == 5
          and isinstance(r["numpy"][1], list) and len(r["numpy"][1]) == 624
          and isinstance(r.get("python"), list) and len(r["python"]) == 3 and isinstance(r["python"][1], list))
    if not ok:
        return "no NumPy/Python RNG state"
    if not isinstance(meta.get("optimizers"), dict) or not isinstance(meta.get("collector"), dict):
        return "no optimiser or collector state"
    obs = tensors.get("collector.obs")
    if obs is not None and (obs.dtype != param_dtype or not bool(torch.isfinite(obs).all())):
        return f"collector.obs is {obs.dtype}"
    return ""


def save_model(run_dir: Path, policy: Any, cfg: Any, env: Any, dev: torch.device, name: str = "model",
               evaluation: dict[str, Any] | None = None) -> None:
    """``run_dir/NAME.{safetensors,json}``, which ``ascent.load`` reads; ``evaluation`` records
    the evaluation that chose it (the best model's)."""
    from ascent.build import versions
    from ascent.config import to_dict

    meta = {
        "algo": cfg.algo,
        "env_id": cfg.env_id,
        "obs_dim": env.obs_dim,
        "action": env.action.to_dict(),
        "image": env.image,
        "flatten_obs": env.flatten_obs,
        "config": to_dict(cfg),
        "versions": versions(dev),
    }
    if evaluation is not None:
        meta["evaluation"] = evaluation
    save_tensors(run_dir / name, policy.state_dict(), meta, "model")


def best_evaluation(run_dir: Path) -> float:
    """The mean return that chose ``run_dir/best_model`` (``eval_every``), or -inf before one has."""
    if not (run_dir / "best_model.safetensors").exists():
        return float("-inf")
    _, meta = load_tensors(run_dir / "best_model", "model")
    return float(meta["evaluation"]["mean_return"])


def _rng_state() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    np_state: Any = np.random.get_state()  # the legacy tuple
    py_state = random.getstate()
    tensors: dict[str, torch.Tensor] = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        tensors["rng.cuda"] = torch.cuda.get_rng_state()
    return tensors, {
        "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "python": python_rng_meta(py_state),
    }


def python_rng_meta(state: tuple[Any, ...]) -> list[Any]:
    """A ``random`` state as JSON (``random.getstate()`` or an instance's)."""
    return [state[0], list(state[1]), state[2]]


def python_rng_state(meta: list[Any]) -> tuple[Any, ...]:
    """The state ``python_rng_meta`` wrote, for ``setstate``."""
    return int(meta[0]), tuple(int(x) for x in meta[1]), meta[2]


def _set_rng_state(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    torch.set_rng_state(tensors["rng.torch"])
    if "rng.cuda" in tensors and torch.cuda.is_available():
        torch.cuda.set_rng_state(tensors["rng.cuda"])
    n = meta["numpy"]
    np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    random.setstate(python_rng_state(meta["python"]))


def save_checkpoint(run_dir: Path, cfg: Any, policy: Any, optimizers: dict[str, Any], collector: Any, env: Any,
                    counters: Counters, gradient: dict[str, str] | None = None) -> None:
    """Everything an exact resume needs: weights, optimiser state, RNGs, collector and env state."""
    tensors: dict[str, torch.Tensor] = {f"policy.{k}": v for k, v in policy.state_dict().items()}
    opt_meta = {name: flatten_state(f"opt.{name}", opt.state_dict(), tensors) for name, opt in optimizers.items()}
    rng_tensors, rng_meta = _rng_state()
    tensors.update(rng_tensors)
    collector_meta, collector_tensors = collector.state()
    tensors.update(collector_tensors)
    meta = {
        "algo": cfg.algo,
        "counters": asdict(counters),
        "rows": {"episodes": counters.episodes, "updates": counters.updates},
        "optimizers": opt_meta,
        "rng": rng_meta,
        "collector": collector_meta,
        "env": None if cfg.backend == "ray" else env.get_state(),
        "gradient": gradient,
    }
    save_tensors(run_dir / "checkpoint", tensors, meta, "checkpoint")


def restore(run_dir: Path, cfg: Any, policy: Any, optimizers: dict[str, Any], collector: Any, env: Any,
            dev: torch.device) -> tuple[Counters, str, dict[str, str] | None]:
    """Load ``save_checkpoint``'s file into the run's objects; (the counters, one line saying how,
    the gradient path's record)."""
    from ascent.logging import truncate_csv
    from ascent.seeds import derive_seed

    tensors, meta = load_tensors(run_dir / "checkpoint", "checkpoint")
    if meta.get("algo") != cfg.algo:
        raise AscentError(f"checkpoint in {run_dir} is for {meta.get('algo')}, config for {cfg.algo}")
    counters = _counters(meta, run_dir)
    problem = _bad_checkpoint(tensors, meta, counters, policy, run_dir)
    if problem:
        raise AscentError(f"checkpoint in {run_dir} is damaged ({problem}); restore it, or start the run afresh")
    try:
        policy.load_state_dict({k[len("policy."):]: v.to(dev) for k, v in tensors.items() if k.startswith("policy.")})
        for name, opt in optimizers.items():
            opt.load_state_dict(unflatten_state(meta["optimizers"][name], tensors))
    except (RuntimeError, KeyError, ValueError, TypeError) as e:
        raise AscentError(f"checkpoint in {run_dir} does not fit this config ({str(e).splitlines()[0]})") from None
    truncate_csv(run_dir / "episodes.csv", meta["rows"]["episodes"])
    truncate_csv(run_dir / "updates.csv", meta["rows"]["updates"])
    _drop_evaluations_after(run_dir / "evaluations.csv", counters.steps)
    _set_rng_state(tensors, meta["rng"])
    env_state = meta.get("env")
    done_at = f"update {counters.updates}, step {counters.steps:,}"
    if env_state is not None:
        env.reset(seed=cfg.seed)
        env.set_state(env_state)
    # a Ray collector keeps its workers' env states in its own part, under "workers"
    if env_state is not None or meta["collector"].get("workers") is not None:
        collector.load(meta["collector"], tensors)
        return counters, f"resumed {run_dir} at {done_at} with the exact environment state", meta.get("gradient")
    fresh = {k: v for k, v in tensors.items() if k != "collector.obs"}
    collector.load({**meta["collector"], "seed": derive_seed(cfg.seed, "resume", counters.updates)}, fresh)
    return counters, (f"resumed {run_dir} at {done_at}; this env's state cannot be copied, "
                      "so collection starts fresh episodes (the episode in progress at the checkpoint is dropped)"
                      ), meta.get("gradient")


def _drop_evaluations_after(path: Path, steps: int) -> None:
    """Keep the evaluations made up to the checkpoint's step (``eval_every``): the resumed run
    makes the later ones again, as the uninterrupted run did."""
    from ascent.logging import truncate_csv

    if not path.exists():
        return
    with open(path, newline="") as f:
        # a row cut short by a kill has no later cells (None): it is dropped with those after it
        kept = sum(1 for row in csv.DictReader(f) if None not in row.values() and int(row["step"]) <= steps)
    truncate_csv(path, kept)

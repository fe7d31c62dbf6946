"""Atomic output directories, trajectory files and provenance."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import platform
import shutil
import tempfile
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["atomic_dir", "save_trajectory", "provenance", "write_json", "write_text", "open_run_dir", "config_hash"]

TRAJECTORY_COLUMNS = (
    "t",
    "zs",
    "zs_dot",
    "zu",
    "zu_dot",
    "zr",
    "zr_dot",
    "u",
    "zs_ddot",
    "zu_ddot",
    "disturbance",
    "disturbance_hat",
)


@contextlib.contextmanager
def atomic_dir(target: str | Path) -> Iterator[Path]:
    """Write a directory atomically: yields a temporary sibling, renamed on success.

    On an exception the temporary directory is removed and ``target`` is left
    exactly as it was (absent, or with its previous contents). On success a
    previous ``target`` is replaced as a whole.
    """
    target = Path(target).resolve()
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if target.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
        os.rename(target, old / "prev")
    os.rename(tmp, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def write_text(path: Path, text: str) -> None:
    """Write a file atomically (temporary file, then rename)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def write_json(path: Path, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_jsonable) + "\n")


def _jsonable(x: Any) -> Any:
    if isinstance(x, (np.generic,)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if hasattr(x, "__array__"):
        return np.asarray(x).tolist()
    return str(x)


def save_trajectory(traj: Any, directory: Path, name: str) -> None:
    """``name.npz`` (every field) and ``name.csv`` (the scalar signals plus flat / flat_hat)."""
    directory = Path(directory)
    arrays = {k: np.asarray(v) for k, v in vars(traj).items() if v is not None}  # x_hat: "lqg" only
    np.savez(directory / f"{name}.npz", **arrays)
    cols = list(TRAJECTORY_COLUMNS)
    data = [arrays[c] for c in cols]
    for k in range(4):
        cols += [f"flat_{k}", f"flat_hat_{k}"]
        data += [arrays["flat"][:, k], arrays["flat_hat"][:, k]]
    cols.append("ok")
    data.append(arrays["ok"].astype(int))
    with open(directory / f"{name}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for row in zip(*data, strict=True):
            w.writerow([f"{v:.10g}" for v in row])


def provenance(config: Any = None, seed: Any = None) -> dict[str, Any]:
    """Versions, machine, time, and the config / seed that made a result."""
    import jax
    import matplotlib

    import qcar_jax

    versions = {
        "qcar_jax": qcar_jax.__version__,
        "jax": jax.__version__,
        "numpy": np.__version__,
        "matplotlib": matplotlib.__version__,
        "python": platform.python_version(),
    }
    with contextlib.suppress(Exception):
        import jaxlib

        versions["jaxlib"] = jaxlib.__version__
    with contextlib.suppress(Exception):
        import optax

        versions["optax"] = optax.__version__
    return {
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": f"{platform.machine()} {platform.system()} ({os.cpu_count()} cpus)",
        "jax_backend": jax.default_backend(),
        "versions": versions,
        "config": config,
        "seed": seed,
    }


def config_hash(raw: Any) -> str:
    """A short stable hash of a parsed config (what ``--resume`` checks)."""
    import hashlib

    return hashlib.sha256(json.dumps(raw, sort_keys=True, default=str).encode()).hexdigest()[:16]


def open_run_dir(out: Path, raw: Any, seed: Any, resume: bool, extra: dict[str, Any] | None = None) -> None:
    """Prepare a resumable run directory (tuning, sweeps).

    New run: ``out`` must be absent or empty; ``out/config.json`` (config, its hash,
    provenance and ``extra``) is written atomically. ``resume``: ``out/config.json``
    must have been written by the same config. Errors are ``ValueError`` naming ``out``.
    """
    out = Path(out)
    h = config_hash(raw)
    meta = out / "config.json"
    if resume:
        prev = json.loads(meta.read_text()).get("config_hash") if meta.is_file() else None
        if prev != h:
            raise ValueError(f"--resume: {out}/config.json was made by a different config (hash {prev} != {h})")
        return
    if out.exists() and any(out.iterdir()):
        raise ValueError(
            f"--out {str(out)!r}: exists and is not empty (use --resume to continue a run, or a new directory)"
        )
    out.mkdir(parents=True, exist_ok=True)
    write_json(meta, {"config_hash": h, "config": raw, **(extra or {}), "provenance": provenance(raw, seed)})

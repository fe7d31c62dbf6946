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

__all__ = [
    "atomic_dir",
    "check_out",
    "seal_run_dir",
    "save_trajectory",
    "provenance",
    "write_json",
    "write_text",
    "write_npz",
    "atomic_file",
    "open_run_dir",
    "config_hash",
]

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


RUN_MARKER = ".qcar-jax-run.json"  # in every output directory qcar-jax writes: the verb and its files


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _own_files(directory: Path) -> set[str]:
    """The files of ``directory`` (relative POSIX paths), the run marker excluded."""
    return {p.relative_to(directory).as_posix() for p in directory.rglob("*") if p.is_file() and p.name != RUN_MARKER}


def _read_marker(directory: Path) -> dict[str, Any] | None:
    try:
        marker = json.loads((directory / RUN_MARKER).read_text())
    except (OSError, ValueError):
        return None
    return marker if isinstance(marker, dict) and isinstance(marker.get("verb"), str) else None


def _legacy_run(directory: Path) -> bool:
    try:
        return "config_hash" in json.loads((directory / "config.json").read_text())
    except (OSError, ValueError, TypeError):
        return False


def check_out(out: str | Path, verb: str, *, resume: bool = False, overwrite: bool = False) -> str:
    """Decide what ``verb`` may do with its output directory ``out``; never deletes anything.

    Returns ``"new"`` (absent, or an empty directory), ``"resume"`` or
    ``"overwrite"``. Raises ``ValueError`` naming ``--out`` when ``out`` is an
    existing file, a non-empty directory qcar-jax did not write for ``verb``,
    a run directory of ``verb`` without ``resume`` / ``overwrite``, or (for
    ``overwrite``) one holding files the run did not write (a user's notes):
    those are listed and nothing is touched.
    """
    out = Path(out)
    where = f"--out {str(out)!r}"
    if out.exists() and not out.is_dir():
        raise ValueError(f"{where}: is an existing file; give a directory that does not exist yet (or is empty)")
    if not out.exists() or not any(out.iterdir()):
        return "new"  # with resume too: a run killed before it wrote anything starts afresh
    marker = _read_marker(out)
    if marker is None and resume and _legacy_run(out):
        return "resume"  # a run directory from before run markers (config.json with its hash)
    if marker is None:
        raise ValueError(
            f"{where}: exists, is not empty and was not written by qcar-jax; nothing was changed "
            "(give a new or empty directory)"
        )
    if marker["verb"] != verb:
        raise ValueError(
            f"{where}: is a `qcar-jax {marker['verb']}` output directory, not a `{verb}` one; nothing was changed "
            "(give a new or empty directory)"
        )
    if resume:
        return "resume"
    if not overwrite:
        hint = "--resume to continue it, --overwrite to replace it" if verb in ("tune", "sweep") else "--overwrite"
        raise ValueError(f"{where}: holds an earlier `qcar-jax {verb}` run; nothing was changed (pass {hint})")
    listed = marker.get("files")
    if not isinstance(listed, list):
        raise ValueError(
            f"{where}: holds an unfinished `qcar-jax {verb}` run, so qcar-jax cannot tell its files from others; "
            "nothing was changed (--resume to finish it, or remove it yourself)"
        )
    foreign = sorted(_own_files(out) - set(listed))
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise ValueError(
            f"{where} --overwrite: holds files qcar-jax did not write ({shown}); nothing was changed "
            "(move them, or give another directory)"
        )
    return "overwrite"


def seal_run_dir(directory: str | Path, verb: str) -> None:
    """Record in ``directory``'s run marker that ``verb`` wrote its files (all but those the marker calls foreign).

    A file found in a run directory when a run is resumed (and not listed by the
    marker as the run's own) is recorded as foreign and never claimed, so a
    later ``--overwrite`` refuses instead of deleting it.
    """
    directory = Path(directory)
    foreign = set((_read_marker(directory) or {}).get("foreign") or [])
    write_json(
        directory / RUN_MARKER,
        {
            "verb": verb,
            "files": sorted(_own_files(directory) - foreign),
            "foreign": sorted(foreign),
            "written": datetime.now(UTC).isoformat(),
        },
    )


def remove_run_files(directory: str | Path) -> None:
    """Delete the files a sealed run directory's marker lists (after :func:`check_out` said ``"overwrite"``)."""
    directory = Path(directory).resolve()
    marker = _read_marker(directory) or {}
    for rel in marker.get("files") or []:
        path = (directory / rel).resolve()
        if directory in path.parents and path.is_file():
            path.unlink()
    for sub in sorted((p for p in directory.rglob("*") if p.is_dir()), key=lambda p: -len(p.parts)):
        with contextlib.suppress(OSError):
            sub.rmdir()  # only if empty
    (directory / RUN_MARKER).unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_dir(target: str | Path, verb: str = "simulate", *, overwrite: bool = False) -> Iterator[Path]:
    """Write ``verb``'s output directory atomically: yields a temporary sibling, renamed on success.

    Before anything is written, :func:`check_out` decides whether ``target``
    may be used (absent or empty; or an earlier run of ``verb`` with only its
    own files, when ``overwrite``), so nothing qcar-jax did not write is ever
    replaced. On an exception the temporary directory is removed and
    ``target`` is left exactly as it was. On success the directory gets a run
    marker listing its files and the usual permissions (``0777 & ~umask``).
    """
    target = Path(target).resolve()
    check_out(target, verb, overwrite=overwrite)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    try:
        yield tmp
        seal_run_dir(tmp, verb)
        os.chmod(tmp, 0o777 & ~_umask())
        check_out(target, verb, overwrite=overwrite)  # again: the user may have added a file meanwhile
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


@contextlib.contextmanager
def atomic_file(path: str | Path, mode: str = "w") -> Iterator[Any]:
    """Open ``path`` for writing atomically: a temporary sibling, renamed over ``path`` on success.

    The file gets the usual permissions (``0666 & ~umask``); on an exception the
    temporary is removed and ``path`` is left as it was.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_text(path: str | Path, text: str) -> None:
    """Write a text file atomically (:func:`atomic_file`)."""
    with atomic_file(path, "w") as f:
        f.write(text)


def write_npz(path: str | Path, **arrays: Any) -> None:
    """``np.savez`` atomically (:func:`atomic_file`)."""
    with atomic_file(path, "wb") as f:
        np.savez(f, **arrays)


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


def _git_state() -> dict[str, Any] | None:
    """The commit of the source tree qcar_jax runs from (and whether it had changes), if it is a git checkout."""
    import subprocess

    src = Path(__file__).resolve().parent

    def git(*args: str) -> str:
        res = subprocess.run(["git", *args], cwd=src, capture_output=True, text=True, timeout=10, check=True)
        return res.stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None  # an installed copy (no checkout), or git is missing
    return {"commit": commit, "dirty": dirty}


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
        "git": _git_state(),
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


def open_run_dir(
    out: Path,
    raw: Any,
    seed: Any,
    resume: bool,
    extra: dict[str, Any] | None = None,
    *,
    verb: str,
    overwrite: bool = False,
) -> None:
    """Prepare a resumable run directory of ``verb`` (``"tune"``, ``"sweep"``).

    New run: ``out`` must be absent or empty; ``out/config.json`` (config, its hash,
    provenance and ``extra``) and the run marker are written atomically.
    ``resume``: ``out`` must be a ``verb`` run whose ``config.json`` was written by
    the same config. ``overwrite``: ``out`` must be a finished ``verb`` run holding
    only its own files; they are removed first. Anything else (a file at ``out``,
    a directory qcar-jax did not write) is a ``ValueError`` naming ``--out``, and
    nothing is touched (:func:`check_out`).
    """
    out = Path(out)
    h = config_hash(raw)
    meta = out / "config.json"
    mode = check_out(out, verb, resume=resume, overwrite=overwrite)
    if mode == "resume":
        prev = json.loads(meta.read_text()).get("config_hash") if meta.is_file() else None
        if prev != h:
            raise ValueError(f"--resume: {out}/config.json was made by a different config (hash {prev} != {h})")
        marker = _read_marker(out) or {"verb": verb, "files": None}
        if isinstance(marker.get("files"), list):  # a finished run: what it did not list is someone else's
            marker["foreign"] = sorted(set(marker.get("foreign") or []) | (_own_files(out) - set(marker["files"])))
        write_json(out / RUN_MARKER, marker)
        return
    if mode == "overwrite":
        remove_run_files(out)
    out.mkdir(parents=True, exist_ok=True)  # mode 0777 & ~umask
    write_json(out / RUN_MARKER, {"verb": verb, "files": None, "started": datetime.now(UTC).isoformat()})
    write_json(meta, {"config_hash": h, "config": raw, **(extra or {}), "provenance": provenance(raw, seed)})

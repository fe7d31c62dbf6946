"""Where the benchmark finds the clone's configs."""

from __future__ import annotations

from pathlib import Path

__all__ = ["config_path"]


def config_path(name: str) -> Path:
    """``configs/NAME`` of this clone: from the working directory, or beside the package (editable install)."""
    for root in (Path.cwd(), Path(__file__).resolve().parents[2]):
        p = root / "configs" / name
        if p.is_file():
            return p
    raise FileNotFoundError(f"configs/{name} not found: run the benchmark from the root of a qcar_jax clone")

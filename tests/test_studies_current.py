"""The shipped studies quote the shipped tuned poles: a new configs/tuned_poles.json without the
studies regenerated from it (experiments/tune_poles.py, then road_joins_before_after.py,
digital.py, compare_controllers.py: docs/tuning.md, "Straight road joins") fails here, instead of
leaving pages that describe other poles."""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NAMES = ("wc", "zc", "wo", "zo", "po")
TUNED = json.loads((ROOT / "configs" / "tuned_poles.json").read_text())


def _close(quoted: list[float], exact: list[float], digits: int) -> bool:
    """Each quoted value is the exact one rounded to ``digits`` significant digits."""
    return all(float(f"{e:.{digits}g}") == pytest.approx(v, rel=1e-12) for v, e in zip(quoted, exact, strict=True))


def _exact(key: str) -> list[float]:
    return [TUNED[key][n] for n in NAMES]


def test_tuning_results_page_lists_the_shipped_poles():
    text = (ROOT / "docs" / "tuning_results.md").read_text()
    sections = text.split("## configs/")[1:]
    assert [s.split("\n", 1)[0] for s in sections] == ["tune.toml", "tune_robust.toml"]
    for section, suffix in zip(sections, ("", "_robust"), strict=True):
        for scheme in ("model", "lumped"):
            rows = re.findall(
                rf"^\| {scheme} \| tuned \| ([^|]+)\| ([^|]+)\| ([^|]+)\| ([^|]+)\| ([^|]+)\|", section, re.M
            )
            assert len(rows) == 1, (scheme, suffix)
            assert _close([float(v) for v in rows[0]], _exact(scheme + suffix), 4), (scheme + suffix, rows[0])


def test_before_after_page_scores_the_shipped_poles_as_the_smooth_ones():
    record = json.loads((ROOT / "docs" / "road_joins_before_after.json").read_text())
    for cfg, scheme in (("tune", "model"), ("tune", "lumped"), ("tune_robust", "model"), ("tune_robust", "lumped")):
        key = scheme if cfg == "tune" else f"{scheme}_robust"
        assert record[f"{cfg}/{scheme}/smooth"]["poles"] == _exact(key)
        # the poles tuned on straight joins are a different set (the page compares two)
        assert record[f"{cfg}/{scheme}/straight"]["poles"] != _exact(key)


def test_digital_results_compare_with_the_shipped_continuous_poles():
    text = (ROOT / "docs" / "digital_results.md").read_text()
    quoted = re.findall(r"^\| continuously tuned \(tuned_poles\.json\), continuous ideal \| ([^|]+) \|", text, re.M)
    assert len(quoted) == 2  # the 1-ms and the 0.5-ms tables
    for q in quoted:
        assert _close([float(v) for v in q.split("/")], _exact("model"), 3), q


def test_the_comparison_starts_the_chapter_family_from_the_shipped_poles():
    cfg = tomllib.loads((ROOT / "configs" / "compare.toml").read_text())
    start = cfg["families"]["chapter"]["poles"]
    assert _close([start[n] for n in NAMES], _exact("model"), 4), start

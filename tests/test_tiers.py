"""The CI tier (tests/conftest.py): of a function in CI_VARIANTS, CI runs the variants named and the
others carry `full`; a name that matches no collected variant stops the run; under
QCAR_JAX_TEST_FAST_CODEGEN=1 the default_codegen tests are deselected and reported. (Every
collection of the suite runs the same hook on the real tests, so a renamed variant fails CI.)"""

from pathlib import Path
from types import SimpleNamespace

import conftest
import pytest


class _Item:
    def __init__(self, fname: str, func: str, variant: str | None):
        self.path = Path("tests") / fname
        self.originalname = func
        self.name = func + (f"[{variant}]" if variant else "")
        self.callspec = SimpleNamespace(id=variant) if variant else None
        self.marks: set[str] = set()

    def add_marker(self, mark):
        self.marks.add(mark.name)

    def get_closest_marker(self, name):
        return name if name in self.marks else None


class _Config:
    def __init__(self, args=("tests",)):
        self.args = list(args)
        self.deselected: list = []
        self.lines: list[str] = []
        self.hook = SimpleNamespace(pytest_deselected=lambda items: self.deselected.extend(items))
        rep = SimpleNamespace(write_line=self.lines.append)
        self.pluginmanager = SimpleNamespace(get_plugin=lambda name: rep)


def _run(monkeypatch, items, ci=None, default=None, fast=False, args=("tests",), whole=None):
    monkeypatch.setattr(conftest, "CI_VARIANTS", ci or {})
    monkeypatch.setattr(conftest, "FULL_ONLY", whole or set())
    monkeypatch.setattr(conftest, "DEFAULT_CODEGEN", default or {})
    monkeypatch.setattr(conftest, "FAST_CODEGEN", fast)
    cfg = _Config(args)
    conftest.pytest_collection_modifyitems(cfg, items)
    return cfg


def test_unnamed_variants_are_full_and_other_tests_untouched(monkeypatch):
    items = [_Item("test_a.py", "test_f", v) for v in ("x", "y", "z")] + [
        _Item("test_a.py", "test_g", "x"),
        _Item("test_b.py", "test_f", "y"),
        _Item("test_a.py", "test_h", None),
    ]
    _run(monkeypatch, items, ci={"test_a.py::test_f": ["y"]})
    assert [sorted(i.marks) for i in items] == [["full"], [], ["full"], [], [], []]


def test_a_name_that_matches_no_variant_stops_the_run(monkeypatch):
    items = [_Item("test_a.py", "test_f", v) for v in ("x", "y")]
    with pytest.raises(pytest.UsageError, match="test_a.py::test_f has no variant 'w'"):
        _run(monkeypatch, items, ci={"test_a.py::test_f": ["x", "w"]})
    with pytest.raises(pytest.UsageError, match="has no variant 'q'"):
        _run(monkeypatch, items, default={"test_a.py::test_f": ["q"]})
    # a function not collected at all (another file run alone) is no error, nor a run of chosen variants
    _run(monkeypatch, items, ci={"test_c.py::test_f": ["x"]})
    _run(monkeypatch, items[:1], ci={"test_a.py::test_f": ["x", "y"]}, args=["tests/test_a.py::test_f[x]"])


def test_an_empty_list_would_leave_a_function_out_of_ci_and_is_refused(monkeypatch):
    items = [_Item("test_a.py", "test_f", v) for v in ("x", "y")]
    with pytest.raises(pytest.UsageError, match="names no variant"):
        _run(monkeypatch, items, ci={"test_a.py::test_f": []})


def test_fast_codegen_deselects_and_reports_the_default_codegen_tests(monkeypatch):
    def make():
        return [_Item("test_a.py", "test_f", v) for v in ("x", "y")] + [_Item("test_b.py", "test_g", None)]

    default = {"test_a.py::test_f": ["y"], "test_b.py::test_g": None}
    items = make()
    cfg = _run(monkeypatch, items, default=default, fast=True)
    assert [i.name for i in items] == ["test_f[x]"]
    assert sorted(i.name for i in cfg.deselected) == ["test_f[y]", "test_g"]
    assert len(cfg.lines) == 1 and "2 default_codegen tests deselected" in cfg.lines[0]
    items = make()  # without fast codegen they run, marked
    cfg = _run(monkeypatch, items, default=default, fast=False)
    assert [sorted(i.marks) for i in items] == [[], ["default_codegen"], ["default_codegen"]] and not cfg.deselected


def test_full_only_marks_whole_tests_and_files_and_refuses_a_stale_name(monkeypatch):
    items = [_Item("test_a.py", "test_f", v) for v in ("x", "y")] + [
        _Item("test_a.py", "test_g", None),
        _Item("test_b.py", "test_h", None),
        _Item("test_b.py", "test_i", None),
    ]
    _run(monkeypatch, items, whole={"test_a.py::test_f", "test_b.py"})
    assert [sorted(i.marks) for i in items] == [["full"], ["full"], [], ["full"], ["full"]]
    with pytest.raises(pytest.UsageError, match="FULL_ONLY names 'test_a.py::test_gone'"):
        _run(monkeypatch, [_Item("test_a.py", "test_g", None)], whole={"test_a.py::test_gone"})
    _run(monkeypatch, [_Item("test_a.py", "test_g", None)], whole={"test_c.py::test_f"})  # file not collected

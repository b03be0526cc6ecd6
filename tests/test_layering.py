"""The package's internal boundaries (issue 14): a module may use another package's names only
through that package's `__init__` (`from diffpose.estimate import Camera`, never
`from diffpose.estimate._camera import Camera` or a `_private` name), and no package imports
the application layer above it.

Packages: the sub-packages of `diffpose` (`geometry`, `estimate`, `calibrate`, `analysis`,
`images`, `io`, `simulate`, `plots`). The top-level modules (`cli`, `pipeline`, `demo`, the
`_cli_*`/`_batch`/`_solve_points` helpers) are the application layer; like the packages they
reach a package's names through its `__init__` only. The root's private utility modules
`_outputs` (atomic file writes, run folders) and `_cache` (compilation cache) are shared by
all: they import nothing from the packages.
"""

import ast
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "src" / "diffpose"
PACKAGES = ("geometry", "estimate", "calibrate", "analysis", "images", "io", "simulate",
            "plots")
SHARED_ROOT_MODULES = ("_outputs", "_cache", "_units")
# The layer map (docs/architecture.md): a package may import the packages of lower rank only.
RANK = {"geometry": 0, "estimate": 1, "images": 2, "calibrate": 3, "io": 4, "analysis": 4,
        "simulate": 5, "plots": 5}
# Known upward calls, each a lazy import inside one method: `Comparison.plot` draws with
# `diffpose.plots.plot_comparison` (a convenience for the most common figure).
UPWARD = {("analysis", "plots")}


def _modules():
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
            package_parts = parts
        else:
            package_parts = parts[:-1]
        yield path, parts, package_parts


def _imports(path, package_parts):
    """`(line, target module parts, imported names)` of every `diffpose` import."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package_parts[: len(package_parts) - node.level + 1]
                target = base + (node.module.split(".") if node.module else [])
            elif (node.module or "").split(".")[0] == "diffpose":
                target = node.module.split(".")
            else:
                continue
            yield node.lineno, target, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "diffpose":
                    yield node.lineno, alias.name.split("."), []


def _check(where, own, target, names):
    """Problems of one import by a module of package `own` (None: the application layer)."""
    if len(target) == 1:  # `from diffpose import x` / `from .. import x`: modules by name
        out = []
        for name in names:
            out += _check(where, own, ["diffpose", name], [])
        return out
    tpkg = target[1]
    if tpkg == own or tpkg in SHARED_ROOT_MODULES:
        return []  # inside one package anything goes
    if tpkg not in PACKAGES:
        if own is not None and (own, tpkg) not in UPWARD:
            return [f"{where}: package {own} imports the application module "
                    f"{'.'.join(target)}"]
        return []
    out = []
    if own is not None and RANK[tpkg] >= RANK[own] and (own, tpkg) not in UPWARD:
        out.append(f"{where}: {own} may not import {tpkg} (layering)")
    if any(p.startswith("_") for p in target[2:]):
        out.append(f"{where}: private module {'.'.join(target)}")
    bad = [n for n in names if n.startswith("_")]
    if bad:
        out.append(f"{where}: private names {bad} of {'.'.join(target)}")
    return out


def _violations():
    out = []
    for path, parts, package_parts in _modules():
        own = parts[1] if len(parts) > 1 and parts[1] in PACKAGES else None
        for line, target, names in _imports(path, package_parts):
            out += _check(f"{path.relative_to(ROOT.parent)}:{line}", own, target, names)
    return out


def test_no_cross_package_private_imports():
    bad = _violations()
    assert not bad, "\n".join(bad)


def test_only_the_plots_package_draws():
    """matplotlib is imported by `diffpose.plots` and the application layer only."""
    bad = []
    for path, parts, _ in _modules():
        own = parts[1] if len(parts) > 1 and parts[1] in PACKAGES else None
        if own is None or own == "plots":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            mods = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                    [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            bad += [f"{path.relative_to(ROOT.parent)}:{node.lineno}: {m}" for m in mods
                    if m.split(".")[0] == "matplotlib"]
    assert not bad, "\n".join(bad)


def test_the_checker_sees_a_private_import(tmp_path, monkeypatch):
    """The parser itself: relative and absolute private imports are both caught."""
    pkg = tmp_path / "diffpose" / "analysis"
    pkg.mkdir(parents=True)
    (tmp_path / "diffpose" / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "_x.py").write_text("from ..estimate._camera import Camera\n"
                               "from diffpose.estimate import _chi2\n"
                               "from diffpose.estimate import solve_pose\n"
                               "from .. import pipeline\n"
                               "from diffpose import simulate\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path / "diffpose")
    bad = _violations()
    assert len(bad) == 4, bad
    assert any("private module diffpose.estimate._camera" in b for b in bad)
    assert any("_chi2" in b for b in bad)
    assert any("pipeline" in b for b in bad)
    assert any("analysis may not import simulate" in b for b in bad)


if __name__ == "__main__":
    pytest.main([__file__])

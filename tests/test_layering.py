"""The dependency rules of DESIGN.md, checked on the source: rff_core is the bottom layer, service never
imports worker, and worker never imports the API routes."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FORBIDDEN = {
    "rff_core": ("service", "worker", "fastapi", "sqlalchemy", "celery", "redis", "kombu", "alembic"),
    "service": ("worker", "torch"),
    "worker": ("service.api",),
}


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
    return found


def _violations(package: str, root: Path = ROOT) -> list[str]:
    bad = []
    for path in sorted((root / package).rglob("*.py")):
        for lineno, module in _imports(path):
            for banned in FORBIDDEN[package]:
                if module == banned or module.startswith(banned + "."):
                    bad.append(f"{path.relative_to(root)}:{lineno} imports {module}")
    return bad


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_respects_dependency_rules(package: str) -> None:
    assert (ROOT / package / "__init__.py").exists()
    assert _violations(package) == []


def test_checker_detects_a_forbidden_import(tmp_path: Path) -> None:
    (tmp_path / "rff_core" / "sub").mkdir(parents=True)
    (tmp_path / "rff_core" / "sub" / "x.py").write_text("import os\nfrom sqlalchemy.orm import Session\n")
    (tmp_path / "rff_core" / "y.py").write_text("import service.settings\nimport rff_core.data\n")
    assert _violations("rff_core", tmp_path) == [
        "rff_core/sub/x.py:2 imports sqlalchemy.orm",
        "rff_core/y.py:1 imports service.settings",
    ]

"""The one-way doors: learning imports neither app nor worker; app never imports worker;
the client imports nothing of the server."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {
    "learning": {"app", "worker", "fastapi", "sqlalchemy", "celery", "starlette"},
    "app": {"worker"},
    # the client installs without the server: httpx and numpy only
    "client": {"app", "worker", "learning", "torch", "fastapi", "sqlalchemy", "celery", "starlette",
               "gymnasium", "tqdm", "typer"},
}


def imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            roots |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            roots.add(node.module.split(".")[0])
    return roots


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_keeps_its_doors(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files
    offenders = {
        str(f.relative_to(ROOT)): sorted(imported_roots(f) & FORBIDDEN[package]) for f in files
    }
    assert {f: bad for f, bad in offenders.items() if bad} == {}


def test_no_pickle_loading_anywhere():
    pickle_loaders = re.compile(r"allow_pickle=True|(?<![\w.])torch\.load\(|^\s*import pickle", re.M)
    for package in ("learning", "app", "worker"):
        for f in (ROOT / package).rglob("*.py"):
            assert not pickle_loaders.search(f.read_text()), f

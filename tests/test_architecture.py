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
    "worker": {"fastapi", "starlette"},
}
WORKER_MAY_IMPORT_FROM_APP = {
    "app.config", "app.db.models", "app.db.session", "app.services", "app.storage", "app.volumes",
    "app.queue", "app.schemas.job_params",
}  # fmt: skip
"""The worker reaches the app only through its settings, tables, services, stores (and their
volumes' free space) and the typed parameters of its jobs."""
ROW_BUILDING_METHODS = {"add", "add_all", "merge"}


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


def imported_modules(path: Path) -> set[str]:
    modules = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            modules |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            modules.add(node.module)
    return modules


def test_worker_reaches_the_app_only_through_its_allowed_modules():
    offenders = {}
    for f in sorted((ROOT / "worker").rglob("*.py")):
        used = {m for m in imported_modules(f) if m == "app" or m.startswith("app.")}
        allowed = WORKER_MAY_IMPORT_FROM_APP
        bad = sorted(m for m in used if not any(m == a or m.startswith(a + ".") for a in allowed))
        if bad:
            offenders[str(f.relative_to(ROOT))] = bad
    assert offenders == {}


def test_worker_builds_rows_only_through_app_services():
    """Rows (datasets, policy versions, evaluations) are added by ``app.services``, the code the
    routes use; the worker only updates its jobs' rows."""
    offenders = []
    for f in sorted((ROOT / "worker").rglob("*.py")):
        tree = ast.parse(f.read_text())
        tables = {
            alias.asname or alias.name
            for node in ast.walk(tree)
            if isinstance(node, ast.ImportFrom) and node.module == "app.db.models"
            for alias in node.names
        } - {"utcnow"}
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            func = node.func
            if (isinstance(func, ast.Name) and func.id in tables) or (
                isinstance(func, ast.Attribute) and func.attr in ROW_BUILDING_METHODS
            ):
                offenders.append(f"{f.relative_to(ROOT)}:{node.lineno}: {ast.unparse(func)}(...)")
    assert offenders == []


LEARNING_LAYERS = ("spec", "models", "train", "serving")
"""Inside ``learning``, each of these imports only the ones before it (and data, checks, ...):
the shared spec sits below the families, the families below training and serving."""


def test_learning_imports_run_one_way():
    """No module imports its own importer, not even under TYPE_CHECKING (the ten-file circle
    that models -> serving.policy / train.config -> models once was)."""
    offenders = {}
    for rank, layer in enumerate(LEARNING_LAYERS):
        path = ROOT / "learning" / layer
        files = sorted(path.rglob("*.py")) if path.is_dir() else [path.with_suffix(".py")]
        above = {f"learning.{name}" for name in LEARNING_LAYERS[rank + 1 :]}
        for f in files:
            used = imported_modules(f)
            bad = sorted(m for m in used if any(m == a or m.startswith(a + ".") for a in above))
            if bad:
                offenders[str(f.relative_to(ROOT))] = bad
    assert offenders == {}

"""The import boundaries hold over the whole project, and the check finds each kind of breach in a
synthetic project (so it cannot pass by finding nothing)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.architecture.imports import check_file, check_tree, module_name

ROOT = Path(__file__).resolve().parents[2]


def test_the_project_keeps_its_import_boundaries() -> None:
    violations = check_tree(ROOT)
    assert violations == [], "\n".join(map(str, violations))


def test_every_checked_folder_has_modules() -> None:
    for folder in ("app/bandit", "app", "sim", "tests", "scripts", "docs/scripts"):
        assert list((ROOT / folder).rglob("*.py")), folder


def _project(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    for rel in list(files):
        for parent in Path(rel).parents:
            if parent != Path(".") and not (tmp_path / parent / "__init__.py").exists():
                (tmp_path / parent / "__init__.py").write_text("")
    return tmp_path


BASE = {
    "app/bandit/core.py": "import math\nimport numpy as np\nfrom scipy import stats\n_helper = 1\n",
    "app/bandit/other.py": "from app.bandit.core import _helper\n",  # private within its package: allowed
    "app/services/work.py": "from app.bandit import core\n",
    "sim/engine.py": "from app.bandit.core import stats\n_loop = 1\n",
    "tests/helpers.py": "X = 1\n",
    "scripts/tool.py": "from sim.engine import stats\n",
}


def test_a_clean_synthetic_project_passes(tmp_path: Path) -> None:
    root = _project(tmp_path, BASE)
    assert check_tree(root) == []


@pytest.mark.parametrize(
    ("path", "source", "rule"),
    [
        ("sim/fine.py", "import sim.engine as e\nx = e._loop\n", None),  # private within its package
        ("app/bandit/fine.py", "from app.bandit.core import _helper\n", None),
        ("app/bandit/bad.py", "from app.services import work\n", "app/bandit imports only itself"),
        ("app/bandit/bad.py", "import fastapi\n", "app/bandit imports only the standard library"),
        ("app/bandit/bad.py", "from sqlalchemy import select\n", "app/bandit imports only the standard library"),
        ("app/api/bad.py", "from sim import engine\n", "app imports neither sim nor tests"),
        ("app/api/bad.py", "import tests.helpers\n", "app imports neither sim nor tests"),
        ("app/bandit/bad.py", "from sim.engine import stats\n", "app imports neither sim nor tests"),
        ("sim/bad.py", "from app.services.work import core\n", "sim imports of app only the core"),
        ("sim/bad.py", "import app.main\n", "sim imports of app only the core"),
        ("scripts/bad.py", "from tests.helpers import X\n", "scripts import no test module"),
        ("docs/scripts/bad.py", "import tests.helpers\n", "scripts import no test module"),
        ("scripts/bad.py", "from sim.engine import _loop\n", "a private name is imported from outside its package"),
        ("tests/bad.py", "from app.bandit.core import _helper\n", "a private name is imported"),
        ("sim/bad.py", "from app.bandit import core\nx = core._helper\n", "a private name is used"),
        ("tests/bad.py", "import sim.engine as e\nx = e._loop\n", "a private name is used"),
        ("tests/bad.py", "from app.bandit._hidden import y\n", "a private module is imported"),
    ],
)
def test_each_kind_of_breach_is_found(tmp_path: Path, path: str, source: str, rule: str | None) -> None:
    root = _project(tmp_path, {**BASE, "app/bandit/_hidden.py": "y = 1\n", path: source})
    found = [v for v in check_tree(root) if v.path == path]
    if rule is None:
        assert found == []
        return
    assert any(v.rule.startswith(rule) for v in found), found
    assert check_file(root, root / path) == found


def test_relative_imports_are_resolved(tmp_path: Path) -> None:
    root = _project(tmp_path, {**BASE, "app/api/bad.py": "from ...sim import engine\n"})
    found = check_tree(root)
    assert [v.rule for v in found] == ["app imports neither sim nor tests"], found


def test_module_names() -> None:
    assert module_name(ROOT, ROOT / "app/bandit/policy.py") == "app.bandit.policy"
    assert module_name(ROOT, ROOT / "app/bandit/__init__.py") == "app.bandit"

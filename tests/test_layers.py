"""The import layers (pyproject.toml's import-linter contracts) hold, and they would catch
a wrong import: a copy of the tree with one bad import breaks them, naming both modules."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # every test here starts processes

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("schemas", "common", "processes", "tools", "bench")
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"


def lint_imports(tree: Path) -> subprocess.CompletedProcess:
    """import-linter over the five packages found in `tree` (a folder with a teledemo/
    namespace holding them), with this checkout's contracts."""
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(tree)}
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache", "--config", str(ROOT / "pyproject.toml")],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.fixture
def tree_copy(tmp_path: Path) -> Path:
    """The five packages copied under tmp_path/teledemo/, to break on purpose."""
    for package in PACKAGES:
        shutil.copytree(
            ROOT / package,
            tmp_path / "teledemo" / package,
            ignore=shutil.ignore_patterns("__pycache__"),
        )
    return tmp_path


def test_the_layers_hold_in_this_checkout(tree_copy):
    out = lint_imports(tree_copy)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "0 broken" in out.stdout


@pytest.mark.parametrize(
    ("module", "bad_import", "names"),
    [
        (
            "processes/bridge.py",
            "from teledemo.tools import launch",
            "teledemo.processes.bridge -> teledemo.tools.launch",
        ),
        (
            "processes/logger.py",
            "from teledemo.processes import mapper",
            "teledemo.processes.logger -> teledemo.processes.mapper",
        ),
        (
            "common/bus.py",
            "from teledemo.processes.configs import web",
            "teledemo.common.bus -> teledemo.processes.configs.web",
        ),
        (
            "schemas/topics.py",
            "from teledemo.common import rate",
            "teledemo.schemas.topics -> teledemo.common.rate",
        ),
        (
            "bench/harness.py",
            "from teledemo.tools.lib import resample",
            "teledemo.bench.harness -> teledemo.tools.lib.resample",
        ),
    ],
)
def test_a_wrong_import_breaks_a_contract_naming_both_modules(tree_copy, module, bad_import, names):
    path = tree_copy / "teledemo" / module
    path.write_text(path.read_text() + f"\n{bad_import}  # noqa\n")
    out = lint_imports(tree_copy)
    assert out.returncode != 0, out.stdout
    assert names in out.stdout, out.stdout

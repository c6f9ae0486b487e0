"""The package's import rules (pyproject.toml [tool.importlinter]) hold, and would catch a break."""

import shutil
import subprocess
import sys
from pathlib import Path

PROJECT = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _lint_imports(root: Path) -> subprocess.CompletedProcess:
    env = {"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"}
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache"],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_the_import_contracts_are_kept():
    out = _lint_imports(PROJECT)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "0 broken" in out.stdout and "7 kept" in out.stdout, out.stdout


def test_the_contracts_catch_a_circle_and_a_torch_import(tmp_path):
    """The circle the flat layout had (the engine taking noise from evaluation), and torch in
    the wire format: each breaks a contract."""
    shutil.copytree(
        PROJECT / "starnetd", tmp_path / "starnetd", ignore=shutil.ignore_patterns("__pycache__")
    )
    shutil.copy(PROJECT / "pyproject.toml", tmp_path)
    streaming = tmp_path / "starnetd" / "engine" / "streaming.py"
    streaming.write_text(
        streaming.read_text().replace(
            "from starnetd.engine.noise import",
            "from starnetd.research.evaluate import ErrorSums\nfrom starnetd.engine.noise import",
            1,
        )
    )
    messages = tmp_path / "starnetd" / "wire" / "messages.py"
    messages.write_text(
        messages.read_text().replace("import msgpack\n", "import msgpack\nimport torch\n", 1)
    )
    out = _lint_imports(tmp_path)
    assert out.returncode != 0
    verdicts = [line for line in out.stdout.splitlines() if line.endswith(("KEPT", "BROKEN"))]
    broken = {
        line.removesuffix(" BROKEN").split(":")[0].split(" (")[0]
        for line in verdicts
        if line.endswith("BROKEN")
    }
    assert {
        "layers",
        "wire imports no torch",
        "no import cycles between the modules of a package",
    } <= broken, out.stdout
    assert "starnetd.engine.streaming -> starnetd.research.evaluate" in out.stdout, out.stdout
    assert "starnetd.wire.messages -> torch" in out.stdout, out.stdout

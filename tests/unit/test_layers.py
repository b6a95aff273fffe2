"""The layers (docs/ARCHITECTURE.md) hold: import-linter's contract in pyproject.toml ([tool.importlinter]), run on
the installed package's source, kept. A module that imports upward (e.g. teleop.control importing teleop.record,
or teleop.ik importing teleop.control) breaks it and fails here, naming the import."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_the_layers_contract_is_kept():
    lint = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    assert lint is not None, "lint-imports (import-linter, a dev dependency) is not installed beside this python"
    out = subprocess.run([lint, "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert "Contracts: 1 kept, 0 broken." in out.stdout, out.stdout[-2000:]

"""scripts/setup.sh for real, on a copy of this checkout: the README's Quickstart commands on
an externally managed system Python (PEP 668) and inside an active virtual env.

Opt-in (``LAA_TEST_SETUP=1``): it installs torch and every dependency into fresh
environments, which takes minutes and needs the package index.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STOCK_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
TINY = "train=tiny eval=tiny train.progress=false"

pytestmark = pytest.mark.skipif(
    os.environ.get("LAA_TEST_SETUP") != "1",
    reason="installs into fresh environments (minutes, package index): LAA_TEST_SETUP=1",
)


def copy_checkout(dest: Path) -> Path:
    """The checkout's files (tracked and untracked, not ignored) under ``dest``."""
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    for name in files:
        if (ROOT / name).is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, dest / name)
    return dest


def bare_env(path: str, **extra: str) -> dict:
    """The environment of a shell with no virtual or conda env active."""
    drop = ("VIRTUAL_ENV", "CONDA_PREFIX", "PYTHON", "PYTHONPATH")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    return {**env, "PATH": path, **extra}


def sh(command: str, cwd: Path, env: dict) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        ["bash", "-c", command], cwd=cwd, env=env, capture_output=True, text=True, timeout=1200
    )
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-4000:])
    return proc


def quickstart() -> tuple[str, str]:
    """The README's two Quickstart commands."""
    section = (ROOT / "README.md").read_text().split("## Quickstart\n", 1)[1].split("\n## ")[0]
    run_cmd, test_cmd = re.findall(r"```bash\n(.*?)\n```", section, flags=re.DOTALL)
    return run_cmd, test_cmd


def test_an_externally_managed_python_gets_a_project_venv(tmp_path):
    python3 = shutil.which("python3", path=STOCK_PATH)
    refused = python3 and subprocess.run(
        [python3, "-m", "pip", "install", "--dry-run", "--no-deps", "six"],
        capture_output=True,
        text=True,
    )
    if not refused or "externally-managed-environment" not in refused.stderr:
        pytest.skip(f"python3 on {STOCK_PATH} is not an externally managed Python with pip")
    repo = copy_checkout(tmp_path / "repo")
    env = bare_env(STOCK_PATH)
    run_cmd, test_cmd = quickstart()
    sh(f"{run_cmd} {TINY} hydra.run.dir={tmp_path / 'run'}", repo, env)
    assert (tmp_path / "run" / "metrics.json").is_file()
    sh(f"{test_cmd} tests/test_validate.py", repo, env)
    where = sh(
        "scripts/python -c 'import sys, torch; print(sys.prefix, torch.__version__)'", repo, env
    )
    prefix, version = where.stdout.split()
    assert Path(prefix) == repo / ".venv" and version.startswith("2.13.0")
    config = (repo / ".venv" / "pyvenv.cfg").read_text()
    assert "include-system-site-packages = false" in config


def test_inside_an_active_venv_setup_installs_there(tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True)
    repo = copy_checkout(tmp_path / "repo")
    env = bare_env(f"{venv / 'bin'}:{os.environ['PATH']}", VIRTUAL_ENV=str(venv))
    sh("bash scripts/setup.sh", repo, env)
    assert not (repo / ".venv").exists()
    shown = sh("scripts/python -m pip show laa-rl", repo, env).stdout
    assert f"Editable project location: {repo}" in shown
    assert str(venv) in sh("scripts/python -c 'import sys; print(sys.prefix)'", repo, env).stdout

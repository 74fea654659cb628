"""A wheel built from the repository installs into a clean virtual environment and imports from there,
under the one `edgerecon.*` namespace (nothing generic like `tasks` at the top of site-packages)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOMS = ("flows", "tasks", "cluster", "models")


def _sub_packages() -> set[str]:
    """Every package under the rooms, as installed (`models/simulation` -> `edgerecon.models.simulation`)."""
    found = set()
    for room in ROOMS:
        for init in (REPO / room).rglob("__init__.py"):
            found.add(".".join(["edgerecon", *init.parent.relative_to(REPO).parts]))
    return found


def test_every_sub_package_is_listed_in_pyproject():
    # setuptools installs only the packages listed; a sub-package left out is missing from the wheel
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    assert _sub_packages() <= listed, f"not in [tool.setuptools] packages: {sorted(_sub_packages() - listed)}"


def _run(
    cmd: list[str], cwd: Path, extra_env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env.update(extra_env or {})
    res = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    if res.returncode != 0:
        raise AssertionError(f"{cmd} failed ({res.returncode}):\n{res.stdout}\n{res.stderr}")
    return res


@pytest.mark.slow
def test_wheel_installs_and_imports_in_a_clean_venv(tmp_path):
    # Build from a copy of the repository's build inputs, so the build leaves no build/ or
    # egg-info behind in the shared working tree.
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        if (REPO / name).is_file():
            shutil.copy2(REPO / name, src / name)
    for room in ROOMS:
        shutil.copytree(REPO / room, src / room, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    dist = tmp_path / "dist"
    pip_wheel = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q"]
    _run([*pip_wheel, "-w", str(dist), str(src)], tmp_path)
    (wheel,) = dist.glob("edgerecon-*.whl")

    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/", 1)[0] for n in names}
    dist_info = {t for t in top if t.endswith(".dist-info")}
    assert top - dist_info == {"edgerecon"}, sorted(top)
    assert len(dist_info) == 1
    for package in _sub_packages():
        assert f"{package.replace('.', '/')}/__init__.py" in names, package
    assert "edgerecon/tasks/capture/calibration.py" in names
    entry_points = zipfile.ZipFile(wheel).read(f"{dist_info.pop()}/entry_points.txt").decode()
    assert "edgerecon = edgerecon.flows.cli:main" in entry_points

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp_path)
    py = venv / "bin" / "python"
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(py),
            "install",
            "-q",
            "--no-deps",
            "--no-index",
            str(wheel),
        ],
        tmp_path,
    )
    code = (
        "import edgerecon.tasks, edgerecon.models, edgerecon.flows, edgerecon.cluster, importlib.util\n"
        "for m in (edgerecon.tasks, edgerecon.models, edgerecon.flows, edgerecon.cluster):\n"
        "    print(m.__file__)\n"
        "print(importlib.util.find_spec('tasks'), importlib.util.find_spec('models'))\n"
    )
    out = _run([str(py), "-c", code], tmp_path).stdout.split("\n")
    site = (venv / "lib").resolve()
    for line in out[:4]:
        assert Path(line).resolve().is_relative_to(site), (line, site)  # from the wheel, not the repo
    assert out[4] == "None None"  # no generic top-level packages

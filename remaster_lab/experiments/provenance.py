"""
What a run ran on (``provenance``): the git commit of the code and whether it was changed, the
versions of the libraries that decide its numbers, the CPU, and the backend of the update. The
runner writes it into ``config.json`` (at the start and at every resume) and ``done.json``, so that
a study can tell which runs share one version of the code.
"""

from __future__ import annotations

import functools
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

import sb3_remaster

#: The distributions whose versions a run records (distribution name -> key in ``versions``).
RECORDED_DISTRIBUTIONS = {
    "sb3-remaster": "sb3_remaster",
    "torch": "torch",
    "numba": "numba",
    "numpy": "numpy",
    "stable-baselines3": "stable_baselines3",
    "gymnasium": "gymnasium",
}
#: The package's source folder: its commit is the code's.
PACKAGE_DIR = Path(sb3_remaster.__file__).resolve().parent


def _git(*args: str) -> str | None:
    try:
        result = subprocess.run(
            ["git", *args], cwd=PACKAGE_DIR, capture_output=True, text=True, timeout=10, check=True
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return result.stdout.strip()


@functools.cache
def git_state() -> dict[str, Any]:
    """
    ``{"git_commit": sha or None, "git_dirty": bool or None}`` of the checkout the package is
    imported from (None outside a git checkout, e.g. an installed wheel). ``git_dirty``: a tracked
    file of the package (``sb3_remaster/``) differs from the commit; results and docs do not count.
    Cached: the code of a running process does not change.
    """
    commit = _git("rev-parse", "HEAD")
    if not commit:
        return {"git_commit": None, "git_dirty": None}
    changes = _git("status", "--porcelain", "--untracked-files=no", "--", ".")
    return {"git_commit": commit, "git_dirty": None if changes is None else bool(changes)}


def library_versions() -> dict[str, str | None]:
    """The installed version of each of ``RECORDED_DISTRIBUTIONS`` (None if it is not installed)."""
    versions: dict[str, str | None] = {}
    for distribution, key in RECORDED_DISTRIBUTIONS.items():
        try:
            versions[key] = metadata.version(distribution)
        except metadata.PackageNotFoundError:
            versions[key] = None
    versions["sb3_remaster"] = sb3_remaster.__version__  # the imported code's, also when not installed
    return versions


@functools.cache
def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance(backend: str | None, fused_update: bool | None = None) -> dict[str, Any]:
    """
    Everything ``config.json`` and ``done.json`` record about the code and machine of a run.

    :param backend: The name of the update's backend (``ReMASTERPolicy.backend.name``: ``"cpu-kernels"``
        or ``"pytorch"``).
    :param fused_update: Whether the update runs as one compiled call (``ReMASTER.fused_update_in_use``;
        its neuronal noise has its own generator, so it changes a seeded run); None: not known.
    """
    return {
        **git_state(),
        "versions": library_versions(),
        "python": platform.python_version(),
        "cpu": cpu_model(),
        "backend": backend,
        "fused_update": fused_update,
    }

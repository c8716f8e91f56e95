"""Provenance of a run: the command line, package versions and the source's git revision."""

from __future__ import annotations

import datetime
import importlib.metadata
import subprocess
import sys
from pathlib import Path

PACKAGES = ("shadowfit", "jax", "jaxlib", "jaxopt", "numpy", "scipy", "rawpy", "colour-science", "scikit-image",
            "matplotlib", "tifffile")
GIT_TIMEOUT_S = 5.0


def package_versions() -> dict:
    """name -> installed version (None where not installed)."""
    versions = {"python": sys.version.split()[0]}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def git_revision() -> dict | None:
    """{"commit", "dirty"} of the git checkout this package runs from; None outside one (an
    installed wheel) or without git."""
    source = Path(__file__).resolve().parent.parent

    def git(*args):
        return subprocess.run(["git", "-C", str(source), *args], capture_output=True, text=True,
                              timeout=GIT_TIMEOUT_S, check=True).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": dirty}


def provenance(command_line=None, **extra) -> dict:
    """What produced an output: the command line (default ``sys.argv``), the UTC time, package
    versions, the git revision, and ``extra`` entries (e.g. seeds, dtype)."""
    argv = list(sys.argv if command_line is None else command_line)
    return {"command_line": argv, "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "versions": package_versions(), "git": git_revision(), **extra}

"""Whole output directories replaced atomically (a capture directory, the demo's output)."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path


def replace_directory(staging, target) -> None:
    """Move the complete directory ``staging`` onto ``target`` (a sibling). An existing ``target`` is
    moved aside first and removed only once the new one is in place."""
    staging, target = Path(staging), Path(target)
    if not target.exists():
        os.rename(staging, target)
        return
    retired = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
    os.rename(target, retired / target.name)
    os.rename(staging, target)
    shutil.rmtree(retired, ignore_errors=True)

"""Atomic output files: each is written to a temporary file in its target
directory and moved into place with :func:`os.replace`, so a reader never sees
a partial file and a failure leaves nothing behind.

:func:`staged_outputs` groups several files: none is moved into place unless
all were written.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np

from formats.directories import replace_directory  # noqa: F401  (re-exported: the demo writes directories too)


class _Stage:
    """Temporary files waiting to be moved onto their targets."""

    def __init__(self):
        self._pending: list[tuple[Path, Path]] = []  # (temporary, target)

    @contextlib.contextmanager
    def open(self, path) -> Iterator:
        """Binary file object whose content becomes ``path`` on commit."""
        target = Path(path)
        temporary = target.with_name(f".{target.name}.{secrets.token_hex(6)}.tmp")
        with open(temporary, "xb") as handle:  # mode follows the umask, unlike mkstemp
            self._pending.append((temporary, target))
            yield handle

    def npz(self, path, arrays: Mapping[str, np.ndarray]) -> None:
        """Stage an uncompressed ``.npz`` archive of ``arrays`` (name -> array)."""
        with self.open(path) as handle:
            np.savez(handle, **{name: np.asarray(value) for name, value in arrays.items()})

    def json(self, path, obj) -> None:
        """Stage ``obj`` as indented JSON; NaN and infinities are refused (not valid JSON)."""
        with self.open(path) as handle:
            handle.write((json.dumps(obj, indent=2, allow_nan=False) + "\n").encode("utf-8"))

    def png(self, path, figure) -> None:
        """Stage a matplotlib ``figure`` rendered as PNG."""
        with self.open(path) as handle:
            figure.savefig(handle, format="png")

    def commit(self) -> None:
        for temporary, target in self._pending:
            os.replace(temporary, target)
        self._pending.clear()

    def discard(self) -> None:
        for temporary, _ in self._pending:
            with contextlib.suppress(FileNotFoundError):
                temporary.unlink()
        self._pending.clear()


@contextlib.contextmanager
def staged_outputs() -> Iterator[_Stage]:
    """Write several outputs all-or-nothing.

    Example:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> with staged_outputs() as stage:
        ...     stage.json(folder / "a.json", {"E": 1.0})
        ...     stage.npz(folder / "b.npz", {"E": np.ones(2)})
        >>> sorted(p.name for p in folder.iterdir())
        ['a.json', 'b.npz']

    Yields:
        A stage with ``npz``, ``json`` and ``png`` methods. When the block
        exits normally every staged file is moved into place; when it raises,
        every temporary file is removed and no target is touched.
    """
    stage = _Stage()
    try:
        yield stage
        stage.commit()
    finally:
        stage.discard()


def write_npz(path, arrays: Mapping[str, np.ndarray]) -> None:
    """Atomically write ``arrays`` (name -> array) as an ``.npz`` archive at ``path``."""
    with staged_outputs() as stage:
        stage.npz(path, arrays)


def write_json(path, obj) -> None:
    """Atomically write ``obj`` as indented JSON at ``path``."""
    with staged_outputs() as stage:
        stage.json(path, obj)


def write_png(path, figure) -> None:
    """Atomically write the matplotlib ``figure`` as a PNG at ``path``."""
    with staged_outputs() as stage:
        stage.png(path, figure)


def radiance_figure(radiance: np.ndarray, x_range, y_range):
    """False-colour map of outgoing radiance on a receiver grid.

    Uses the Agg canvas directly (no pyplot state, no display needed).

    Args:
        radiance: L_out [W/(m^2 sr)], shape (ny, nx), indexed [j, i] with
            row j along receiver y and column i along receiver x.
        x_range: (x0, x1) [m], extent of the grid along receiver x.
        y_range: (y0, y1) [m], extent of the grid along receiver y.

    Returns:
        A :class:`matplotlib.figure.Figure` with y increasing upward, axis
        labels in metres and a colourbar in W/(m^2 sr).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(6.0, 5.0), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    image = axes.imshow(
        np.asarray(radiance), origin="lower", extent=(*x_range, *y_range),
        interpolation="nearest", cmap="inferno",
    )
    axes.set_xlabel("receiver x [m]")
    axes.set_ylabel("receiver y [m]")
    axes.set_title("outgoing radiance $L_\\mathrm{out}$")
    figure.colorbar(image, ax=axes, label="$L_\\mathrm{out}$ [W/(m$^2$ sr)]")
    return figure

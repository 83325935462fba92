"""Where a figure will be written, checked before any work starts (light: every command imports it)."""
from __future__ import annotations

import os


class PlotPathError(ValueError):
    """A figure path that cannot be written: reported before any run starts."""


def _formats() -> set[str]:
    from matplotlib.backend_bases import FigureCanvasBase
    # pgf needs a LaTeX installation, raw and rgba are pixel dumps rather than figures
    return set(FigureCanvasBase.get_supported_filetypes()) - {'pgf', 'raw', 'rgba'}


def plot_path(path: str | None) -> str | None:
    """The path a figure for ``path`` will be written to, checked before any work starts.

    PlotPathError if the directory does not exist or is not writable, or the extension is not one
    matplotlib writes. An existing file is never overwritten: the next free name is returned instead
    (fig.png -> fig-2.png, fig-3.png, ...). None stays None (no figure asked for).
    """
    if path is None:
        return None
    folder = os.path.dirname(os.path.abspath(path))
    stem, ext = os.path.splitext(path)
    formats = _formats()
    if ext.lower().lstrip('.') not in formats:
        raise PlotPathError(f'figure {path}: extension {repr(ext) if ext else "(none)"} is not one matplotlib writes; '
                            f'accepted: {", ".join(sorted(formats))}')
    if not os.path.isdir(folder):
        raise PlotPathError(f'figure {path}: directory {folder} does not exist')
    if not os.access(folder, os.W_OK):
        raise PlotPathError(f'figure {path}: directory {folder} is not writable')
    if os.path.isdir(path):
        raise PlotPathError(f'figure {path}: is a directory')
    n = 1
    free = path
    while os.path.exists(free):
        n += 1
        free = f'{stem}-{n}{ext}'
    return free

"""Listing a dataset folder's files, linked folders included.

A dataset is often laid out with symbolic links (``data/cornell/01 -> /disks/cornell/01``), which
``Path.rglob`` does not enter before Python 3.13. :func:`walk_files` follows them and reads each real
folder once, so a link cycle (``01/again -> ..``) or two links to one folder neither loop nor list a
file twice; each folder left out that way is named in a warning.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Collection
from pathlib import Path

__all__ = ["walk_files"]

logger = logging.getLogger(__name__)


def _folder_key(path: str) -> tuple[int, int] | None:
    """``(device, inode)`` of the folder ``path`` leads to, None when it cannot be read."""
    try:
        stat = os.stat(path)
    except OSError:
        return None
    return stat.st_dev, stat.st_ino


def walk_files(root: Path, skip_folders: Collection[str] = ()) -> list[Path]:
    """Every file under ``root`` at any depth, following linked folders, sorted.

    Parameters
    ----------
    root : Path
        The folder to list (itself possibly a link).
    skip_folders : collection of str
        Names of sub-folders not entered (e.g. Cornell's ``backgrounds``).

    Returns
    -------
    list of Path
        The files (linked files included) as laid out under ``root``, i.e. through the links, not
        their targets, sorted by path. A folder reached a second time (a link cycle, or a second link
        to a folder already read) is left out with a warning.
    """
    root = Path(root)
    visited: dict[tuple[int, int], str] = {}
    root_key = _folder_key(str(root))
    if root_key is not None:
        visited[root_key] = str(root)
    found: list[Path] = []
    for folder, subfolders, files in os.walk(root, followlinks=True):
        kept = []
        for name in sorted(subfolders):
            if name in skip_folders:
                continue
            path = os.path.join(folder, name)
            key = _folder_key(path)
            if key is None:
                continue
            if key in visited:
                logger.warning("%s: leads to %s, a folder already read (a link cycle or a second link to it);"
                               " not read again", path, visited[key])
                continue
            visited[key] = path
            kept.append(name)
        subfolders[:] = kept  # os.walk enters only these
        found.extend(Path(folder) / name for name in files)
    return sorted(found)

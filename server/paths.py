"""Confinement of server-side paths (``RerankArchive``) to the roots given with ``--archive-root``.

Rules (documented in the proto and ``qoq serve --help``):

* no roots configured: every server path is refused (PERMISSION_DENIED);
* a path with a ``..`` component, a NUL byte or an empty path: INVALID_ARGUMENT;
* a relative path is taken relative to the first root; nothing there: NOT_FOUND;
* the path's real location (symlinks resolved) must lie inside a root's real location, and a directory
  archive (zarr) may hold no symlink pointing outside the roots: else PERMISSION_DENIED;
* (an HDF5 file's demos are read from the file itself: qoq.indexer.formats.robomimic.read_hdf5 refuses an external link,
  a virtual or an external dataset among the datasets it reads, INVALID_ARGUMENT.)
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

from qoq.indexer.errors import InvalidInput, NotFound

from .exceptions import PermissionDenied


def _inside(path: str, roots: Sequence[str]) -> bool:
    return any(path == r or path.startswith(r.rstrip(os.sep) + os.sep) for r in roots)


def confine(path: str, roots: Sequence[str | os.PathLike]) -> Path:
    """The resolved path of ``path`` if it is allowed under ``roots``; raises otherwise."""
    if not roots:
        raise PermissionDenied("this server reads no archives from its disk (start it with --archive-root DIR)")
    if not path or "\x00" in path:
        raise InvalidInput("archive path must be a non-empty path without NUL bytes")
    if ".." in Path(path).parts:
        raise InvalidInput(f"archive path {path!r} has a '..' component: not allowed")
    real_roots = [os.path.realpath(r) for r in roots]
    full = path if os.path.isabs(path) else os.path.join(real_roots[0], path)
    real = os.path.realpath(full)
    if not _inside(real, real_roots):
        raise PermissionDenied(f"archive path {path!r} is outside the server's archive roots")
    if not os.path.exists(real):
        raise NotFound(f"archive path {path!r}: nothing there (no such file or folder under the archive roots)")
    if os.path.isdir(real):
        for dirpath, dirnames, filenames in os.walk(real, followlinks=False):
            for name in dirnames + filenames:
                p = os.path.join(dirpath, name)
                if os.path.islink(p) and not _inside(os.path.realpath(p), real_roots):
                    raise PermissionDenied(f"archive {path!r} holds a symlink pointing outside the archive roots")
    return Path(real)

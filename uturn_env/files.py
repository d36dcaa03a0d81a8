"""Atomic file writes (a reader sees the old file or the whole new one, never a half-written one), and the checked
read of the project's ``.npz`` files.

Every file the project writes (results, optima, models, checkpoints, figures, compiled libraries) goes through
:func:`atomic_path` -- directly, for libraries that write the file themselves (``np.savez``, a stable-baselines3
``model.save``, a C compiler's ``-o``), or through :func:`write_atomic` for content already in memory. The new
content goes to a temporary file in the target's folder (same file system, so the final rename is atomic), which
is renamed over the target only once it is complete; on any error the temporary file is removed and the target
left as it was.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = ["atomic_path", "read_npz", "write_atomic"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed over ``path`` when the block ends without error.

    The temporary name ends with ``path``'s suffix (``.zip``, ``.npz``, ``.png`` ...), so that libraries which add
    or read the extension write the file under exactly that name. On an exception inside the block (or a failed
    rename) the temporary file is removed, ``path`` keeps its previous content, and the exception propagates.
    The file gets the usual permissions (0666 less the umask; ``mkstemp`` alone would make it 0600).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_atomic(path: str | os.PathLike[str], content: str | bytes) -> Path:
    """Write ``content`` (text, UTF-8 encoded, or bytes) to ``path`` atomically (:func:`atomic_path`)."""
    if not isinstance(content, (str, bytes)):
        raise TypeError(f"write_atomic writes str or bytes, got {type(content).__name__}")
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(content.encode() if isinstance(content, str) else content)
    return path


def read_npz(path: str | os.PathLike[str], what: str) -> dict[str, Any]:
    """Every array of the ``.npz`` file ``path`` (no pickles); FileNotFoundError when it is missing, ValueError naming
    ``what`` it should have been when it cannot be read."""
    import numpy as np

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no {what} at {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except Exception as err:  # zipfile.BadZipFile, EOFError, OSError, ValueError ...
        raise ValueError(f"{path} is not a readable {what} (.npz): {err}") from err

"""Files replaced atomically: written to a temporary file in the same directory, synced, then
renamed over the target (``os.replace``), so that an error or a Ctrl-C while writing leaves an
earlier file whole and no temporary file (``shared/DESIGN.md``, command-line conventions)."""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import IO


def atomic_write(path: str | os.PathLike, write: Callable[[IO], None], *,
                 binary: bool = True) -> Path:
    """Calls ``write(f)`` on a temporary file beside ``path`` and renames it to ``path``;
    returns ``path`` as a :class:`~pathlib.Path`. The directory must exist."""
    out = Path(path)
    tmp = out.with_name(f".{out.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # mode as umask allows
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out

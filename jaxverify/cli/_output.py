"""How the ``jaxverify`` commands write their results (``shared/DESIGN.md``, Style): output
paths checked before any work, JSON written atomically, JSON lines appended under a lock and
synced line by line, an interrupt that keeps what is complete and exits 130, and the progress
line of long runs (:class:`ProgressLine`, the library's own: the commands hand it to the
library as its ``progress`` callback).
"""

from __future__ import annotations

import fcntl
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Self

from jaxverify._atomic import atomic_write
from jaxverify._progress import ProgressLine
from jaxverify.cli._common import EXIT_INTERRUPTED, CLIError

__all__ = ["PLOT_SUFFIXES", "JsonLinesSink", "ProgressLine", "check_output_path", "interrupted",
           "run_with_outputs", "save_weights_atomic", "write_json_atomic"]

PLOT_SUFFIXES = (".png", ".pdf", ".svg")
"""The figure formats of ``--plot``."""


def _existing_ancestor(path: Path) -> Path:
    """The nearest ancestor of ``path`` that exists (``path.parent`` when it does)."""
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    return parent


def _writable_dir(directory: Path) -> bool:
    """Whether a file can be created in ``directory`` (tried, and removed at once)."""
    try:
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".jaxverify-probe-"):
            return True
    except OSError:
        return False


def _make_parents(flag: str, path: Path) -> None:
    """Creates the missing directories above ``path``; removes those it made if one fails."""
    missing = []
    parent = path.parent
    while not parent.exists():
        missing.append(parent)
        parent = parent.parent
    made = []
    try:
        for directory in reversed(missing):
            directory.mkdir()
            made.append(directory)
    except OSError as exc:
        for directory in reversed(made):
            directory.rmdir()
        raise CLIError(flag, f"expected a directory that can be created for {path}, got "
                             f"{exc.strerror or exc} for {exc.filename}") from None


def check_output_path(flag: str, path: str | os.PathLike | None,
                      suffixes: tuple[str, ...] | None = None, *, what: str = "file") -> Path | None:
    """Checks an output path before any work, and creates its missing parent directories.

    Args:
        flag: the command-line flag, named in the error (``--json``, ``--plot``).
        path: the path given, or None when the flag was not given.
        suffixes: the allowed suffixes (lower case, with the dot); None allows any.
        what: what the file is, for the error (``file``, ``JSON-lines file``).

    Returns:
        ``path`` as a :class:`~pathlib.Path`, or None when ``path`` is None.

    Raises:
        CLIError: ``path`` is a directory or a read-only file, has a suffix not in
            ``suffixes``, or its parent is not a directory, not writable or cannot be created.
            Nothing is left on disk then.
    """
    if path is None:
        return None
    out = Path(path)
    if out.is_dir():
        raise CLIError(flag, f"expected a {what} path, got the directory {out}")
    if suffixes is not None and out.suffix.lower() not in suffixes:
        raise CLIError(flag, f"expected a {what} ending in {', '.join(suffixes)}, got {out}")
    ancestor = _existing_ancestor(out)
    if not ancestor.is_dir():
        raise CLIError(flag, f"expected a {what} path under a directory, got {out} "
                             f"({ancestor} is not a directory)")
    if not _writable_dir(ancestor):
        raise CLIError(flag, f"expected a {what} path in a writable directory, got {out} "
                             f"({ancestor} is not writable)")
    if out.exists() and not os.access(out, os.W_OK):
        raise CLIError(flag, f"expected a writable {what}, got the read-only file {out}")
    _make_parents(flag, out)
    return out


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json_atomic(path: str | os.PathLike, obj, *, indent: int = 2) -> Path:
    """Writes ``obj`` as JSON to ``path`` atomically: a temporary file in the same directory,
    fsync, :func:`os.replace`. An earlier file at ``path`` stays whole until the new one is.

    Args:
        path: the file to write (its directory exists: :func:`check_output_path`).
        obj: a JSON-serialisable object.
        indent: the indentation of :func:`json.dumps`.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    text = json.dumps(obj, indent=indent)
    out = atomic_write(path, lambda f: f.write(text), binary=False)
    _fsync_dir(out.parent)
    return out


class JsonLinesSink:
    """A JSON-lines file appended to, one synced line per record, by one process at a time.

    Rows already in the file are kept; a failing or interrupted run keeps every line it
    wrote. Entering takes an exclusive, non-blocking :func:`fcntl.flock` on the file.

    Args:
        path: the file (created if absent; its directory exists: :func:`check_output_path`).

    Raises:
        CLIError: on entering, when another process holds the lock.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.written = 0
        self._file = None

    def __enter__(self) -> Self:
        f = self.path.open("ab+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            raise CLIError("--json", f"expected a JSON-lines file no other process writes, got "
                                     f"{self.path}, which is being written by another process "
                                     f"(it holds the file's lock)") from None
        end = f.seek(0, os.SEEK_END)
        if end > 0:  # a line cut short by a killed writer gets its newline
            f.seek(end - 1)
            if f.read(1) != b"\n":
                f.write(b"\n")
        self._file = f
        return self

    def write(self, record) -> None:
        """Appends ``record`` as one JSON line, flushed and fsynced."""
        self._file.write(json.dumps(record).encode() + b"\n")
        self._file.flush()
        os.fsync(self._file.fileno())
        self.written += 1

    def __exit__(self, *exc) -> None:
        self._file.close()  # releases the lock
        self._file = None


def interrupted(message: str) -> int:
    """Reports a Ctrl-C in one line on stderr (``interrupted: MESSAGE``); returns 130."""
    print(f"interrupted: {message}", file=sys.stderr, flush=True)
    return EXIT_INTERRUPTED


def run_with_outputs(name: str, args, body) -> int:
    """``body(args)`` after checking ``args.json`` and ``args.plot``; Ctrl-C: one line, 130."""
    check_output_path("--json", args.json)
    check_output_path("--plot", args.plot, PLOT_SUFFIXES)
    try:
        return body(args)
    except KeyboardInterrupt:
        return interrupted(f"{name} stopped before it finished")


def save_weights_atomic(net, path: Path) -> None:
    """:func:`~jaxverify.network.save_weights` to a directory (or ``.npz``) that replaces
    ``path`` whole: no file of an earlier network (a ``W3.csv`` of a deeper one) survives, and
    an interrupted save leaves the earlier directory as it was."""
    import shutil

    from jaxverify.network import save_weights

    if path.suffix == ".npz":
        tmp = path.with_name(path.name + ".tmp.npz")
        save_weights(net, tmp)
        tmp.replace(path)
        return
    tmp = Path(tempfile.mkdtemp(prefix=path.name + ".tmp-", dir=path.parent))
    try:
        save_weights(net, tmp)
        old = None
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=path.name + ".old-", dir=path.parent))
            path.replace(old / path.name)
        tmp.replace(path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)

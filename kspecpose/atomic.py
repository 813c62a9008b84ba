"""Atomic file writes: the one home of "write beside it, then move into place".

A reader (a resumed job, a user's script, a second process) sees either the old file or the whole new one, never a
half-written one: the content goes to a temporary file in the same folder (so the move is a rename on one file
system), which ``os.replace`` then moves over the target; if writing fails the temporary file is removed.
"""

from __future__ import annotations

import functools
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = ["atomic_write", "atomic_write_text"]


def atomic_write(path: str | Path, write: Callable[[Path], object], suffix: str | None = None) -> Path:
    """Write ``path`` through ``write(tmp)``, which must create the file ``tmp``, then move it into place.

    Args:
        path: the file to (re)write; its folder is created.
        write: called once with the temporary path (e.g. ``lambda p: np.savez(p, ...)``,
            ``lambda p: image.save(p)``); whatever it returns is ignored.
        suffix: the temporary file's suffix (default ``path``'s own, so that writers that pick the format
            from it, such as PIL or ``np.savez``, write the right one).

    Returns:
        ``path``.

    Example:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> atomic_write(d / "a.txt", lambda p: p.write_text("hello")).read_text()
        'hello'
        >>> try:
        ...     atomic_write(d / "b.txt", lambda p: 1 / 0)
        ... except ZeroDivisionError:
        ...     pass
        >>> sorted(p.name for p in d.iterdir())  # no temporary file left behind
        ['a.txt']
        >>> oct((d / "a.txt").stat().st_mode & 0o777) == oct(0o666 & ~_umask())  # as any new file, not mkstemp's 0600
        True
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix if suffix is None else suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        # mkstemp makes the file 0600; the moved file gets the mode any new file gets (0644 under umask 022), so a
        # dataset's annotations are as readable as its images.
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


@functools.lru_cache(maxsize=1)
def _umask() -> int:
    # Read once: os.umask can only be read by setting it, which is process-wide.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | Path, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (no newline translation, so CSV line ends stay as written).

    Example:
        >>> import tempfile
        >>> p = atomic_write_text(Path(tempfile.mkdtemp()) / "x" / "t.csv", "a,b\\r\\n1,2\\r\\n")
        >>> p.read_bytes()
        b'a,b\\r\\n1,2\\r\\n'
    """

    def write(tmp: Path) -> None:
        with open(tmp, "w", encoding=encoding, newline="") as f:
            f.write(text)

    return atomic_write(path, write)

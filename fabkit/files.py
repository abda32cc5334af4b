"""Writing a job's files: whole or not at all, and failures that name the file.

Every output is written under a temporary name beside its final one (``.NAME.xxxx.part``)
and renamed over it only when complete, so a stage that fails (a full disk, an
interrupt, an error half-way) leaves the old file or none, never a truncated one that
a later stage would trust. An error of the system while writing names the file: through
a file object, Python's OSError names none, and a full disk said only "No space left on
device".
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

__all__ = ["move_in", "staging", "temp_folder", "write_atomic", "write_atomically"]


def write_atomically(
    path: str | os.PathLike[str], write: Callable[[Path], None]
) -> Path:
    """Call ``write(temporary)`` for a new file beside ``path``, then rename it to ``path``.

    The temporary file is flushed to disk before the rename and removed if ``write``
    fails, so ``path`` is either the old file or the whole new one. ``write`` creates
    the file itself, so it gets the usual permissions.

    Raises
    ------
    OSError
        What ``write`` or the rename raised; one that named no file names ``path``.
    """
    target = Path(path)
    temporary = target.with_name(f".{target.name}.{secrets.token_hex(6)}.part")
    try:
        write(temporary)
        with temporary.open("rb+") as f:
            os.fsync(f.fileno())
        temporary.replace(target)
    except BaseException as err:
        with contextlib.suppress(OSError):
            temporary.unlink()
        if isinstance(err, OSError) and err.filename is None:
            raise OSError(err.errno, err.strerror or str(err), str(target)) from err
        raise
    return target


def write_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` whole or not at all (:func:`write_atomically`)."""
    return write_atomically(path, lambda temporary: temporary.write_bytes(data))


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


def temp_folder(prefix: str, parent: Path) -> Path:
    """A new folder in ``parent`` to fill and rename into place, with the usual mode.

    mkdtemp makes it 0700, which the folder keeps once renamed: on a shared workshop
    computer no one else could open the cut files in it.
    """
    folder = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    folder.chmod(0o777 & ~_umask())
    return folder


@contextlib.contextmanager
def staging(parent: Path, prefix: str) -> Iterator[Path]:
    """A hidden folder in ``parent`` for a stage's files, removed on leaving.

    A stage makes every file there, then :func:`move_in` moves them into place
    together, just before the record that says they are there (``design.json``): an
    interrupted stage then leaves the old files whole, not new ones beside an old
    record that a later stage would trust.
    """
    folder = temp_folder(prefix, parent)
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def move_in(staged: Path, folder: Path) -> list[Path]:
    """Move every file of ``staged`` into ``folder`` (renames: moments, not seconds)."""
    moved = []
    for made in sorted(staged.iterdir()):
        moved.append(made.replace(folder / made.name))
    return moved

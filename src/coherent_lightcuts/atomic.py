"""Files written whole or not at all: to a temporary name beside the target, then renamed.

An interrupted writer (Ctrl-C, a full disk, a crash) leaves any existing file intact and no
partial one, and two writers of one target leave one of their files, complete. Used for
every output file (``film.py``) and the mesh cache's entries (``mesh_cache.py``).
"""

from __future__ import annotations

import os
import secrets
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def replacing(path: str | os.PathLike, suffix: str):
    """Yields a temporary file's name beside ``path`` (ending in ``suffix``) to write; on a
    normal exit it replaces ``path``, on an exception it is removed."""
    path = Path(path)
    tmp = _new_file(path, suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def check_writable(path: str | os.PathLike) -> None:
    """Raises what ``replacing(path, ...)`` would, before any work is done for the file: its
    folder is missing, it is a folder, or no file can be created beside it."""
    os.unlink(_new_file(Path(path), ".probe"))


def _new_file(path: Path, suffix: str) -> str:
    """Creates an empty file of a new name beside ``path`` with the mode the umask gives any
    new file (the kernel applies it: reading the umask means setting it, which races with
    other threads creating files, and mkstemp's 0600 would stay on the output). Errors name
    ``path``, not the temporary name."""
    if not path.parent.is_dir():
        raise FileNotFoundError(f"{path}: the folder {path.parent} does not exist")
    if path.is_dir():  # os.replace would refuse only after the write, naming the temporary file
        raise IsADirectoryError(f"{path} is a folder, not a file to replace")
    for _ in range(100):
        name = path.parent / f".{path.stem}-{secrets.token_hex(6)}{suffix}"
        try:
            os.close(os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return str(name)
        except FileExistsError:
            continue
        except OSError as e:  # (not a subclass of the above)
            raise type(e)(e.errno, f"cannot write {path}: {e.strerror} (in {path.parent})") from None
    raise FileExistsError(f"{path.parent}: no free temporary name")

"""Atomic file writes: a crash leaves either the old file or the whole new one, never a part;
and strict JSON (:func:`finite_json`): no NaN or Infinity in any file or page we write.

Every writer of the project that replaces a file (the server's checkpoint and outputs, tensor
maps, benchmark cells and reports) goes through :func:`replaced_atomically`: the new contents
go to a temporary file in the same directory (``.NAME.XXXXXXXX.tmp``, so that a stale one can
be recognised and removed), are flushed to disk, and are renamed over ``path``; the rename is
flushed too. On any error the temporary file is removed and ``path`` is untouched.
"""

from __future__ import annotations

import json
import math
import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from fmlirl.common.logs import get_logger

log = get_logger("fmlirl.files")


def fsync_file(path: str | Path) -> None:
    """Flush ``path``'s data to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: str | Path) -> None:
    """Flush the directory entry changes (renames, unlinks) of ``path`` to disk, where supported."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some filesystems do not fsync directories
        pass
    finally:
        os.close(fd)


def temp_pattern(name: str) -> str:
    """The glob of the temporary files that :func:`replaced_atomically` makes for file ``name``."""
    return f".{name}.*.tmp"


@contextmanager
def replaced_atomically(path: str | Path, mode: int = 0o666) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` to write the new contents to; when the block ends
    without an error, that file replaces ``path`` (data and rename flushed to disk). The file is
    created with ``mode`` less the umask (0o600 for a private one)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode))
            break
        except FileExistsError:  # another writer's temporary file: draw another name
            continue
    try:
        yield tmp
        fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def write_atomic(path: str | Path, data: str | bytes, mode: int = 0o666) -> None:
    """Replace ``path`` by ``data`` (text is written as UTF-8) atomically."""
    with replaced_atomically(path, mode) as tmp:
        if isinstance(data, str):
            tmp.write_text(data, encoding="utf-8")
        else:
            tmp.write_bytes(data)


_DROP = object()


def finite_only(obj: Any, what: str) -> Any:
    """``obj`` (JSON-like: dicts, lists, numbers, strings) without its non-finite floats: a key
    whose value is NaN or +-inf is dropped, such a list item becomes None; each is logged with
    its path under ``what``. Returns ``obj`` itself when it has none (found at the speed of
    one ``json.dumps``)."""
    try:
        json.dumps(obj, allow_nan=False)
        return obj
    except (ValueError, TypeError):
        pass
    bad: list[str] = []

    def walk(x: Any, path: str) -> Any:
        if isinstance(x, float):
            if math.isfinite(x):
                return x
            bad.append(path)
            return _DROP
        if isinstance(x, dict):
            out = {}
            for k, v in x.items():
                c = walk(v, f"{path}.{k}")
                if c is not _DROP:
                    out[k] = c
            return out
        if isinstance(x, list | tuple):
            return [None if c is _DROP else c for c in (walk(v, f"{path}[{i}]")
                                                        for i, v in enumerate(x))]
        return x

    out = walk(obj, what)
    if not bad:
        return obj
    log.warning("non-finite values not written", where=what, paths=bad[:10], count=len(bad))
    return None if out is _DROP else out


def finite_json(obj: Any, what: str, indent: int | None = None) -> str:
    """``obj`` as strict JSON (``allow_nan=False``): as is when every number in it is finite
    (the cost of one ``json.dumps``), else :func:`finite_only` of it, logged."""
    try:
        return json.dumps(obj, indent=indent, allow_nan=False)
    except ValueError:
        return json.dumps(finite_only(obj, what), indent=indent, allow_nan=False)

"""Logs given as fsspec URLs (s3://, gs://, http(s)://, memory://, ...): listed and copied to
a local temporary file for reading.

An MCAP log is read with random access (its summary sits at the end, the columnar reader
maps chunks), which a remote object store serves badly; each log is therefore copied once,
in blocks, to a temporary file that is removed after its analysis. ``file://`` URLs are plain
paths. fsspec (and the filesystem's own package, e.g. s3fs for s3://) is an optional
dependency: ``pip install 'camplat-ident[fleet]'``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from camplat_ident.io.mcap_read import LogError

COPY_BLOCK = 1 << 22  # bytes per read while copying a remote log


def is_url(text: str | os.PathLike[str]) -> bool:
    """A URL with a protocol other than a Windows drive letter (``s3://b/k``, ``memory://x``)."""
    s = os.fspath(text)
    head, sep, _ = s.partition("://")
    return bool(sep) and len(head) > 1 and head.replace("+", "").replace("-", "").isalnum()


def local_path(url: str) -> Path | None:
    """The path of a ``file://`` URL, else None."""
    return Path(url[len("file://") :]) if url.startswith("file://") else None


def _filesystem(url: str) -> tuple[Any, str]:
    try:
        import fsspec
    except ImportError as err:
        msg = (
            f"{url}: reading logs from URLs needs fsspec; install it with "
            "pip install 'camplat-ident[fleet]'"
        )
        raise LogError(msg) from err
    try:
        fs, path = fsspec.core.url_to_fs(url)
    except (ImportError, ValueError) as err:
        msg = f"{url}: no filesystem for this URL ({err}); install its fsspec package"
        raise LogError(msg) from err
    return fs, str(path)


def expand_url(url: str) -> list[str]:
    """A log URL as given, a folder URL standing for the .mcap files in it (sorted)."""
    fs, path = _filesystem(url)
    try:
        if fs.isdir(path):
            found = sorted(p for p in fs.ls(path, detail=False) if str(p).endswith(".mcap"))
            if not found:
                msg = f"{url}: folder holds no .mcap file"
                raise LogError(msg)
            protocol = url.partition("://")[0]
            return [f"{protocol}://{str(p).split('://', 1)[-1].lstrip('/')}" for p in found]
        if not fs.exists(path):
            msg = f"{url}: no such file"
            raise LogError(msg)
    except OSError as err:
        msg = f"{url}: cannot be listed ({err})"
        raise LogError(msg) from err
    return [url]


@contextlib.contextmanager
def local_copy(url: str) -> Iterator[Path]:
    """A local temporary copy of the log at ``url`` for as long as the context lasts."""
    fs, path = _filesystem(url)
    folder = Path(tempfile.mkdtemp(prefix="camplat-ident-"))
    target = folder / (Path(str(path)).name or "log.mcap")
    try:
        try:
            with fs.open(path, "rb") as src, target.open("wb") as dst:
                shutil.copyfileobj(src, dst, COPY_BLOCK)
        except FileNotFoundError as err:
            msg = f"{url}: no such file"
            raise LogError(msg) from err
        except OSError as err:
            msg = f"{url}: cannot be read ({err})"
            raise LogError(msg) from err
        yield target
    finally:
        shutil.rmtree(folder, ignore_errors=True)

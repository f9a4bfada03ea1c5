"""Outputs staged in their directory under temporary names and renamed into place together,
so that a failed or interrupted run leaves the earlier outputs as they were and no
half-written file."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from camplat_ident.errors import CamplatError


class OutputError(CamplatError):
    """The output directory cannot be written."""


class Staged:
    """The outputs of one run in ``out`` (created if missing): :meth:`put` writes one under a
    temporary name at once (a long log's texts are large: they are not all held), :meth:`path`
    names one for a writer that takes a path, :meth:`commit` renames them all into place and
    :meth:`discard` removes what is left."""

    def __init__(self, out: Path) -> None:
        self.out = out
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            msg = f"{out}: cannot create the output directory ({err.strerror})"
            raise OutputError(msg) from err
        self._temps: dict[str, str] = {}

    def put(self, name: str, data: bytes) -> None:
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=self.out)
        self._temps[name] = tmp
        with os.fdopen(fd, "wb") as f:
            f.write(data)

    def path(self, name: str) -> Path:
        tmp = self.out / f".{name}.{os.getpid()}.part"
        self._temps[name] = str(tmp)
        return tmp

    def commit(self) -> list[Path]:
        umask = os.umask(0)
        os.umask(umask)
        written = []
        for name, tmp in self._temps.items():
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs are ordinary files
            os.replace(tmp, self.out / name)
            written.append(self.out / name)
        self._temps.clear()
        return written

    def discard(self) -> None:
        for tmp in self._temps.values():
            Path(tmp).unlink(missing_ok=True)
        self._temps.clear()

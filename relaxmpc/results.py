"""Tidy results tables: fixed columns, one row per key, rewritten atomically as rows arrive, held
under a lock file while written, and validated when read back for a resume.

Every table the toolkit writes (comparison results, sweep results, benchmark rows, instance
manifests, the reproduction's CSVs) goes through :class:`ResultsTable` or :func:`write_table`.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
from collections.abc import Callable, Iterable
from pathlib import Path

from .errors import InvalidInputError
from .io import atomic_write_text


def format_value(value, digits: int = 12) -> str:
    """A cell: floats with ``digits`` significant digits (``inf``/``nan`` spelled out), the rest
    as text."""
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, float):
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        if math.isnan(value):
            return "nan"
        return f"{value:.{digits}g}"
    if value is None:
        return ""
    return str(value)


def table_text(rows: Iterable[dict], columns: list[str], digits: int = 12) -> str:
    """``rows`` as CSV text with exactly ``columns``."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([format_value(row.get(c, ""), digits) for c in columns])
    return buffer.getvalue()


def write_table(path: str | os.PathLike, rows: Iterable[dict], columns: list[str], digits: int = 12) -> None:
    """Write ``rows`` as CSV with exactly ``columns`` (atomically)."""
    atomic_write_text(path, table_text(rows, columns, digits))


def read_table(path: str | os.PathLike) -> list[dict]:
    """The rows of a CSV file (empty when there is none)."""
    path = Path(path)
    if not path.exists():
        return []
    from .io import read_text

    text = read_text(path, str(path))
    return list(csv.DictReader(io.StringIO(text)))


_HELD: dict[str, int] = {}  # folders this process holds: (re-entrant for one process)


@contextlib.contextmanager
def lock_folder(folder: str | os.PathLike, what: str = "results"):
    """Hold an OS-level exclusive lock (``flock``) on ``folder/.relaxmpc.lock`` while writing: a
    second writer is refused at once, naming the first one's process. The lock dies with its
    process, so a killed writer leaves nothing to clean up, and there is no window between
    taking the lock and owning it. Re-entrant within one process."""
    path = Path(folder) / ".relaxmpc.lock"
    key = str(path.resolve())
    if key in _HELD:
        _HELD[key] += 1
        try:
            yield path
        finally:
            _HELD[key] -= 1
        return
    fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o644)
    try:
        if not _try_lock(fd):
            try:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            except OSError:
                holder = "?"
            raise InvalidInputError("--out", f"another relaxmpc process (pid {holder}) is writing {what} into "
                                             f"{str(folder)!r}")
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        _HELD[key] = 1
        try:
            yield path
        finally:
            del _HELD[key]
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # closing releases the lock


def _try_lock(fd: int) -> bool:
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        import msvcrt

        try:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
            return True
        except OSError:
            return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False


class ResultsTable:
    """A keyed table on disk.

    Parameters
    ----------
    path : path of the CSV file.
    columns : the fixed columns.
    key : the columns that identify a row (a rerun skips rows whose key is present).
    validate : optional ``validate(row) -> bool``; rows read back that fail it (or miss a column)
        are dropped, so that they are computed again.
    digits : significant digits of floats.
    """

    def __init__(self, path: str | os.PathLike, columns: list[str], key: tuple[str, ...],
                 validate: Callable[[dict], bool] | None = None, digits: int = 12):
        self.path = Path(path)
        self.columns = list(columns)
        self.key = tuple(key)
        self.validate = validate
        self.digits = digits
        self._rows: dict[tuple, dict] = {}
        self.dropped = 0

    def key_of(self, row: dict) -> tuple:
        """The key of a row (its key columns as text)."""
        return tuple(str(row.get(k, "")) for k in self.key)

    def load(self) -> ResultsTable:
        """Read the rows already on disk (invalid ones are dropped and counted in ``dropped``)."""
        for row in read_table(self.path):
            if any(row.get(c) in (None, "") and c in self.key for c in self.columns) or \
                    any(c not in row or row[c] is None for c in self.columns) or \
                    (self.validate is not None and not self.validate(row)):
                self.dropped += 1
                continue
            self._rows[self.key_of(row)] = {c: row[c] for c in self.columns}
        return self

    def has(self, *key) -> bool:
        """Whether a row with this key is already in the table (a resumed run skips it)."""
        return tuple(str(k) for k in key) in self._rows

    def add(self, row: dict, write: bool = True) -> None:
        """Add (or replace) a row; with ``write`` the file is rewritten at once."""
        missing = [c for c in self.columns if c not in row]
        if missing:
            raise ValueError(f"row misses columns {missing}")
        self._rows[self.key_of(row)] = {c: format_value(row[c], self.digits) for c in self.columns}
        if write:
            self.write()

    def rows(self) -> list[dict]:
        """The rows, in insertion order."""
        return list(self._rows.values())

    def keep_only(self, keys: set) -> None:
        """Drop the rows whose key is not in ``keys`` (e.g. cases no longer in the sweep)."""
        self._rows = {k: r for k, r in self._rows.items() if k in keys}

    def __len__(self) -> int:
        return len(self._rows)

    def write(self, order: Callable[[dict], object] | None = None) -> None:
        """Rewrite the file atomically, optionally sorted by ``order``."""
        rows = self.rows() if order is None else sorted(self.rows(), key=order)
        write_table(self.path, rows, self.columns, self.digits)


def numeric(*names: str) -> Callable[[dict], bool]:
    """A row validator: the named columns parse as numbers (``inf``/``nan`` allowed)."""

    def check(row: dict) -> bool:
        for name in names:
            try:
                float(row[name])
            except (KeyError, TypeError, ValueError):
                return False
        return True

    return check

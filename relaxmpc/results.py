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


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def lock_folder(folder: str | os.PathLike, what: str = "results"):
    """Hold ``folder/.relaxmpc.lock`` while writing: a second writer is refused (naming the first
    one's process); a lock left by a process that no longer exists is taken over."""
    path = Path(folder) / ".relaxmpc.lock"
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                pid = int(path.read_text().strip() or 0)
            except (OSError, ValueError):
                pid = 0
            if pid and _pid_alive(pid) and pid != os.getpid():
                raise InvalidInputError("--out", f"another relaxmpc process (pid {pid}) is writing {what} into "
                                                 f"{str(folder)!r}") from None
            path.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as fh:
            fh.write(str(os.getpid()))
        break
    try:
        yield path
    finally:
        path.unlink(missing_ok=True)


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

"""Safe reading and writing of the files the toolkit exchanges: only regular files, within a size
limit, strict JSON and TOML, atomic writes with the user's umask, and output folders checked."""

from __future__ import annotations

import json
import math
import os
import stat
import tempfile
from pathlib import Path
from typing import Any

from .errors import InvalidInputError
from .limits import LIMITS

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


UMASK = _umask()


def read_text(path: str | os.PathLike, field: str = "path", max_bytes: float | None = None) -> str:
    """The UTF-8 text of a regular file no larger than ``max_bytes`` (default: the
    ``max_file_mb`` limit); FIFOs, devices and directories are refused without being opened."""
    limit = LIMITS.max_file_mb * 2**20 if max_bytes is None else max_bytes
    name = str(path)
    try:
        info = os.stat(path)
    except OSError as exc:
        raise InvalidInputError(field, f"cannot read {name!r}: {exc.strerror}") from None
    if not stat.S_ISREG(info.st_mode):
        raise InvalidInputError(field, f"{name!r} is not a regular file")
    if info.st_size > limit:
        raise InvalidInputError(field, f"{name!r} has {info.st_size} bytes, more than the limit of {int(limit)} "
                                       "(max_file_mb)")
    try:
        with open(path, "rb") as fh:
            data = fh.read(int(limit) + 1)
    except OSError as exc:
        raise InvalidInputError(field, f"cannot read {name!r}: {exc.strerror}") from None
    if len(data) > limit:
        raise InvalidInputError(field, f"{name!r} grew beyond the limit of {int(limit)} bytes while being read")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise InvalidInputError(field, f"{name!r} is not UTF-8 text") from None


def _reject_constant(token: str):
    raise ValueError(f"{token} is not valid JSON")


def _unique_keys(pairs):
    out = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"duplicate key {key!r}")
        out[key] = value
    return out


def parse_json(text: str, where: str) -> Any:
    """Strict JSON (no NaN/Infinity tokens, no duplicate keys), with one-line errors naming
    ``where``."""
    try:
        return json.loads(text, parse_constant=_reject_constant, object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as exc:
        raise InvalidInputError("instance", f"{where} is not valid JSON (line {exc.lineno}, column {exc.colno}: "
                                            f"{exc.msg})") from None
    except RecursionError:
        raise InvalidInputError("instance", f"{where} is nested too deeply") from None
    except ValueError as exc:  # NaN/Infinity tokens, integers with too many digits
        raise InvalidInputError("instance", f"{where}: {' '.join(str(exc).split())[:120]}") from None


def parse_toml(text: str, where: str) -> dict:
    """TOML with one-line errors naming ``where``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InvalidInputError("config", f"{where} is not valid TOML: {' '.join(str(exc).split())}") from None
    except (RecursionError, ValueError) as exc:
        raise InvalidInputError("config", f"{where} cannot be parsed: {type(exc).__name__}") from None


def json_safe(value: Any) -> Any:
    """``value`` with non-finite floats as None (JSON has no inf/NaN), NumPy scalars as Python."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return json_safe(value.tolist())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    return value


def dumps(value: Any, **kwargs) -> str:
    """Valid JSON only (non-finite numbers become null)."""
    return json.dumps(json_safe(value), allow_nan=False, **kwargs)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename, so that a reader never sees
    a partial file and an interrupted write leaves the old file intact; the file gets the mode the
    user's umask gives a new file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~UMASK)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))


def output_folder(path: str | os.PathLike, field: str = "--out") -> Path:
    """``path`` as a folder to write into (created if needed); a file there is an error."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InvalidInputError(field, f"{str(out)!r} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InvalidInputError(field, f"cannot create {str(out)!r}: {exc.strerror}") from None
    return out

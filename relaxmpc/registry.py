"""Named registries (methods, relaxations, cost terms, constraints, models, paths, strategies):
the one lookup that the library, the configuration files and the command line share."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import Generic, TypeVar

from .errors import InvalidInputError, SolverNotFoundError

T = TypeVar("T")


class Registry(Mapping[str, T], Generic[T]):
    """A mapping from names to entries of one kind, filled with ``register``.

    Parameters
    ----------
    kind : str
        What the entries are, used in error messages (``"method"``, ``"path"``, ...).

    Examples
    --------
    >>> from relaxmpc.registry import Registry
    >>> shapes = Registry("shape")
    >>> @shapes.register("square")
    ... def square(side):
    ...     return side * side
    >>> shapes["square"](3)
    9
    """

    def __init__(self, kind: str, renamed: Mapping[str, str] | None = None):
        self.kind = kind
        self._entries: dict[str, T] = {}
        self.renamed = dict(renamed or {})  # old name -> what to use instead (shown in the error)

    def register(self, name: str, entry: T | None = None, *, replace: bool = False):
        """Add ``entry`` under ``name``; without ``entry``, a decorator that registers its target.

        Parameters
        ----------
        name : str
            A non-empty name without commas, colons or whitespace (it appears in CLI lists).
        entry : object, optional
            What to register.
        replace : bool
            Allow replacing an existing entry of the same name (default: refuse).

        Returns
        -------
        The entry (so that the method can be used as a decorator).
        """
        if not isinstance(name, str) or not name or any(c in name for c in ",: \t\n"):
            raise InvalidInputError(f"{self.kind} name", f"must be a non-empty word without ',' or ':', got {name!r}")

        def add(value: T) -> T:
            if name in self._entries and not replace and self._entries[name] is not value:
                raise InvalidInputError(f"{self.kind} name", f"{name!r} is already registered (pass replace=True)")
            self._entries[name] = value
            return value

        return add if entry is None else add(entry)

    def unregister(self, name: str) -> None:
        """Remove an entry (no error if it is absent)."""
        self._entries.pop(name, None)

    def missing(self, name) -> str:
        """The one message for a name that is not registered: what is available (and, for a
        renamed entry, what it became)."""
        shown = repr(name) if isinstance(name, str) else f"of type {type(name).__name__}"
        text = f"unknown {self.kind} {shown[:60]}; available: {', '.join(self.names())}"
        if isinstance(name, str) and name in self.renamed:
            text += f" ({name!r} was renamed: {self.renamed[name]})"
        return text

    def get_entry(self, name: str) -> T:
        """The entry called ``name``; an unknown name raises :class:`~relaxmpc.SolverNotFoundError`
        listing the available ones."""
        try:
            return self._entries[name]
        except (KeyError, TypeError):
            raise SolverNotFoundError(self.missing(name)) from None

    def lookup(self, name, field: str) -> T:
        """The entry called ``name``; an unknown name is an :class:`~relaxmpc.InvalidInputError` naming
        ``field`` (input from a file or the command line)."""
        if not isinstance(name, str) or name not in self._entries:
            raise InvalidInputError(field, self.missing(name))
        return self._entries[name]

    def snapshot(self) -> dict[str, T]:
        """The entries as they are now (for ``restore``)."""
        return dict(self._entries)

    def restore(self, snapshot: dict[str, T]) -> None:
        """Put the entries back as ``snapshot`` found them (what was registered since is
        removed): runs of examples or tests that register parts leave no trace."""
        self._entries.clear()
        self._entries.update(snapshot)

    def names(self) -> list[str]:
        """The registered names, sorted."""
        return sorted(self._entries)

    def __getitem__(self, name: str) -> T:
        return self.get_entry(name)

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}: {', '.join(self.names())})"


def build_from(registry: Registry[Callable], spec: Mapping, where: str):
    """Construct ``registry[spec['kind']](**rest)`` from a configuration table, naming ``where``
    in errors (unknown kind, bad parameters)."""
    if not isinstance(spec, Mapping):
        raise InvalidInputError(where, f"must be a table with a 'kind', got {type(spec).__name__}")
    params = dict(spec)
    kind = params.pop("kind", None)
    if not isinstance(kind, str):
        raise InvalidInputError(f"{where}.kind", f"is required; available: {', '.join(registry.names())}")
    factory = registry.lookup(kind, f"{where}.kind")
    try:
        return factory(**params)
    except TypeError as exc:
        raise InvalidInputError(where, f"bad parameters for {registry.kind} {kind!r}: {exc}") from None

"""Name registries of the library's plug-in points (attacks, backbones, heads, shifts, suites), stdlib only.

A :class:`NameRegistry` maps names to objects: :meth:`~NameRegistry.decorator` (or :meth:`~NameRegistry.register`)
registers an object under a name and :meth:`~NameRegistry.get` looks one up with an error that lists the registered
names. The public ``register_*`` / ``registered_*`` / ``get_*`` / ``make_*`` functions of
:mod:`lightning_vrob.attacks`, :mod:`lightning_vrob.backbones.registry`, :mod:`lightning_vrob.heads.registry`,
:mod:`lightning_vrob.sim.shifts.base` and :mod:`lightning_vrob.sim.tasks` are thin wrappers around one registry
each (they add only the checks of their kind, e.g. that a shift's name is a shift axis).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class NameRegistry(Generic[T]):
    """Names -> objects, in registration order.

    Args:
        decorator: the public registration function's name, which starts its error messages (e.g.
            ``"register_attack"``) and which the look-up error points to.
        kind: what may be registered, for the error message (e.g. ``"a function"``).
        callable_values: only callables may be registered (attacks, backbones, heads, shifts); False for
            registries of records (the suites' factory, task count and describer).

    Example:
        >>> reg = NameRegistry("register_thing", "a function")
        >>> @reg.decorator("double")
        ... def double(x):
        ...     return 2 * x
        >>> reg.get("double", "thing")(3), reg.names(), "double" in reg
        (6, ['double'], True)
        >>> reg.get("triple", "thing")
        Traceback (most recent call last):
        ...
        ValueError: thing: expected one of ['double'] (see register_thing), got 'triple'
    """

    def __init__(self, decorator: str, kind: str, *, callable_values: bool = True) -> None:
        self._decorator, self._kind, self._callable = decorator, kind, callable_values
        self._items: dict[str, T] = {}

    def _check_name(self, name: object) -> None:
        if not isinstance(name, str) or not name.strip():
            raise ValueError(f"{self._decorator}: expected a non-empty name, got {name!r}")

    def register(self, name: str, obj: T, *, replace: bool = False) -> T:
        """Register ``obj`` under ``name`` and return it; registering the same object again is a no-op.

        Args:
            name: a non-empty string.
            obj: the object.
            replace: let ``obj`` take the name from another object (the suites: a test or a worker process
                registers its suite again with a new factory); otherwise that is an error.

        Raises:
            ValueError: ``name`` is not a non-empty string, or another object has it already (and not ``replace``).
            TypeError: ``obj`` is not callable, in a registry of callables.
        """
        self._check_name(name)
        if self._callable and not callable(obj):
            raise TypeError(f"{self._decorator}: expected {self._kind}, got {obj!r}")
        known = self._items.get(name)
        if not replace and known is not None and known is not obj:
            owner = getattr(known, "__name__", known)
            raise ValueError(f"{self._decorator}: {name!r} is already registered by {owner}")
        self._items[name] = obj
        return obj

    def decorator(self, name: str) -> Callable[[T], T]:
        """A decorator that registers its object under ``name`` (see :meth:`register`).

        Raises:
            ValueError: ``name`` is not a non-empty string (at once), or another object has it already.
            TypeError: the decorated object is not callable.
        """
        self._check_name(name)
        return lambda obj: self.register(name, obj)

    def get(self, name: str, argument: str) -> T:
        """The object registered as ``name``; ``argument`` (the caller's parameter) starts the error message.

        Raises:
            ValueError: no object has that name (the message lists the registered ones).
        """
        if not isinstance(name, str) or name not in self._items:
            raise ValueError(f"{argument}: expected one of {self.names()} (see {self._decorator}), got {name!r}")
        return self._items[name]

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in self._items

    def names(self) -> list[str]:
        """The registered names, in registration order."""
        return list(self._items)

    def copy(self) -> dict[str, T]:
        """Name -> object, in registration order (a copy)."""
        return dict(self._items)

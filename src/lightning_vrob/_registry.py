"""Name registries of the library's plug-in points (attacks, backbones), stdlib only.

A :class:`NameRegistry` maps names to objects: :meth:`~NameRegistry.decorator` registers the decorated object under
a name and :meth:`~NameRegistry.get` looks one up with an error that lists the registered names. The public
``register_*`` / ``registered_*`` / ``get_*`` functions of :mod:`lightning_vrob.attacks` and
:mod:`lightning_vrob.backbones.registry` are thin wrappers around one registry each.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Generic, TypeVar

T = TypeVar("T", bound=Callable[..., Any])


class NameRegistry(Generic[T]):
    """Names -> callables, in registration order.

    Args:
        decorator: the public decorator's name, which starts its error messages (e.g. ``"register_attack"``).
        kind: what may be registered, for the error message (e.g. ``"a function"``).

    Example:
        >>> reg = NameRegistry("register_thing", "a function")
        >>> @reg.decorator("double")
        ... def double(x):
        ...     return 2 * x
        >>> reg.get("double", "thing")(3), list(reg.copy())
        (6, ['double'])
        >>> reg.get("triple", "thing")
        Traceback (most recent call last):
        ...
        ValueError: thing: expected one of ['double'] (see register_thing), got 'triple'
    """

    def __init__(self, decorator: str, kind: str) -> None:
        self._decorator, self._kind = decorator, kind
        self._items: dict[str, T] = {}

    def decorator(self, name: str) -> Callable[[T], T]:
        """A decorator that registers its object under ``name``; registering the same object again is a no-op.

        Raises:
            ValueError: ``name`` is not a non-empty string, or another object has it already.
            TypeError: the decorated object is not callable.
        """
        if not isinstance(name, str) or not name.strip():
            raise ValueError(f"{self._decorator}: expected a non-empty name, got {name!r}")

        def register(obj: T) -> T:
            if not callable(obj):
                raise TypeError(f"{self._decorator}: expected {self._kind}, got {obj!r}")
            known = self._items.get(name)
            if known is not None and known is not obj:
                owner = getattr(known, "__name__", known)
                raise ValueError(f"{self._decorator}: {name!r} is already registered by {owner}")
            self._items[name] = obj
            return obj

        return register

    def get(self, name: str, argument: str) -> T:
        """The object registered as ``name``; ``argument`` (the caller's parameter) starts the error message.

        Raises:
            ValueError: no object has that name (the message lists the registered ones).
        """
        if not isinstance(name, str) or name not in self._items:
            raise ValueError(f"{argument}: expected one of {list(self._items)} (see {self._decorator}), got {name!r}")
        return self._items[name]

    def copy(self) -> dict[str, T]:
        """Name -> object, in registration order (a copy)."""
        return dict(self._items)

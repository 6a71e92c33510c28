"""Action heads selectable by name: ``MultiViewVLAModule(head="<name>")`` and the recipes' ``--model.head``.

A head class (or factory) registered here is built as ``factory(hidden_size=..., chunk_len=..., action_dim=...,
proprio_dim=..., mlp_dim=...)`` and must follow the head contract: an ``nn.Module`` with
``loss(hidden, actions, proprio=None, reduction="mean") -> Tensor`` (a scalar, or ``(B,)`` for ``"none"``) and
``predict(hidden, proprio=None) -> (B, chunk_len, action_dim)``, from the backbone's ``(B, chunk_len, hidden_size)``
query states. ``"oft"`` (:class:`~lightning_vrob.heads.oft.OFTHead`) and ``"flow"``
(:class:`~lightning_vrob.heads.flow.FlowMatchingHead`) are built in.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from lightning_vrob._registry import NameRegistry

HeadFactory = Callable[..., Any]

_HEADS: NameRegistry[HeadFactory] = NameRegistry("register_head", "a class or function")


def register_head(name: str) -> Callable[[HeadFactory], HeadFactory]:
    """Decorator: make ``MultiViewVLAModule(head=name)`` (and :func:`build_head`) build its head with the decorated
    class or factory. Registering the same object again is a no-op.

    Raises:
        ValueError: ``name`` is not a non-empty string, or another object has it already.
        TypeError: the decorated object is not callable.

    Example::

        @register_head("mse")
        class MSEHead(OFTHead):
            def loss(self, hidden, actions, proprio=None, reduction="mean"): ...

        MultiViewVLAModule(backbone="cnn", head="mse", lora=False)
    """
    return _HEADS.decorator(name)


def registered_heads() -> dict[str, HeadFactory]:
    """Head name -> class or factory, in registration order (a copy); ``"oft"`` and ``"flow"`` built in."""
    return _HEADS.copy()


def get_head(name: str) -> HeadFactory:
    """The head class or factory registered as ``name``.

    Raises:
        ValueError: no head has that name (the message names ``head`` and lists the registered ones).
    """
    return _HEADS.get(name, "head")


def build_head(name: str, **kwargs: Any) -> Any:
    """Build the head registered as ``name`` with ``kwargs`` (``hidden_size``, ``chunk_len``, ...).

    Raises:
        ValueError: no head has that name (see :func:`get_head`), or the head rejects an argument.

    Example:
        >>> import lightning_vrob.heads  # registers the built-in heads
        >>> type(build_head("oft", hidden_size=16)).__name__
        'OFTHead'
    """
    return get_head(name)(**kwargs)


__all__ = ["HeadFactory", "build_head", "get_head", "register_head", "registered_heads"]

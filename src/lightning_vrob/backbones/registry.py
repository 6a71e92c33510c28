"""Backbones selectable by name: ``MultiViewVLAModule(backbone="<name>")`` and the recipes' ``--model.backbone``.

A backbone class (or factory) registered here is built as ``factory(hidden_size=..., num_queries=...,
image_size=...)`` and must follow the backbone contract: ``forward(views, instruction) -> (B, num_queries,
hidden_size)`` from raw ``[0, 1]`` views (resizing and normalisation inside, so attack budgets keep their
meaning) and a ``hidden_size`` attribute. The transformers VLMs (``tiny-qwen3.5`` and checkpoint paths or hub
ids) are built by :func:`lightning_vrob.module.build_backbone` itself, because LoRA is applied to them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

_F = TypeVar("_F", bound=Callable[..., Any])
_BACKBONES: dict[str, Callable[..., Any]] = {}


def register_backbone(name: str) -> Callable[[_F], _F]:
    """Decorator: make ``MultiViewVLAModule(backbone=name)`` build its backbone with the decorated class or factory.

    Registering the same object again is a no-op.

    Raises:
        ValueError: ``name`` is not a non-empty string, or another object has it already.
        TypeError: the decorated object is not callable.

    Example::

        @register_backbone("my_vit")
        class MyViTBackbone(nn.Module):
            def __init__(self, hidden_size: int = 128, num_queries: int = 8, image_size: int = 128) -> None: ...

        MultiViewVLAModule(backbone="my_vit", lora=False)
    """
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"register_backbone: expected a non-empty name, got {name!r}")

    def decorate(factory: _F) -> _F:
        if not callable(factory):
            raise TypeError(f"register_backbone: expected a class or function, got {factory!r}")
        known = _BACKBONES.get(name)
        if known is not None and known is not factory:
            raise ValueError(
                f"register_backbone: {name!r} is already registered by {getattr(known, '__name__', known)}"
            )
        _BACKBONES[name] = factory
        return factory

    return decorate


def registered_backbones() -> dict[str, Callable[..., Any]]:
    """Backbone name -> class or factory, in registration order (a copy); ``"cnn"`` and ``"mobilenet"`` built in."""
    return dict(_BACKBONES)


__all__ = ["register_backbone", "registered_backbones"]

"""Backbones selectable by name: ``MultiViewVLAModule(backbone="<name>")`` and the recipes' ``--model.backbone``.

A backbone class (or factory) registered here is built as ``factory(hidden_size=..., num_queries=...,
image_size=...)`` and must follow the backbone contract: ``forward(views, instruction) -> (B, num_queries,
hidden_size)`` from raw ``[0, 1]`` views (resizing and normalisation inside, so attack budgets keep their
meaning) and a ``hidden_size`` attribute. The transformers VLMs (``tiny-qwen3.5`` and checkpoint paths or hub
ids) are built by :func:`lightning_vrob.module.build_backbone` itself, because LoRA is applied to them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from lightning_vrob._registry import NameRegistry

_BACKBONES: NameRegistry[Callable[..., Any]] = NameRegistry("register_backbone", "a class or function")


def register_backbone(name: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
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
    return _BACKBONES.decorator(name)


def registered_backbones() -> dict[str, Callable[..., Any]]:
    """Backbone name -> class or factory, in registration order (a copy); ``"cnn"`` and ``"mobilenet"`` built in."""
    return _BACKBONES.copy()


__all__ = ["register_backbone", "registered_backbones"]

"""Lazy import of optional heavy dependencies with an error naming the pip extra to install."""

from __future__ import annotations

import importlib
from types import ModuleType


def require(module: str, extra: str, purpose: str = "") -> ModuleType:
    """Import ``module`` or raise ``ModuleNotFoundError`` telling which extra installs it.

    Args:
        module: dotted module name, e.g. ``"libero.libero.envs"``.
        extra: the ``lightning_vrob`` extra that provides it, e.g. ``"sim"``.
        purpose: what needs it, for the message.
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as err:
        what = f" (needed for {purpose})" if purpose else ""
        raise ModuleNotFoundError(f"{module!r} is not installed{what}: pip install 'lightning_vrob[{extra}]'") from err

"""What every recipe module shares: the option error and path expansion."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["RecipeConfigError", "resolve_path"]


class RecipeConfigError(ValueError):
    """A recipe option has a bad value; the message starts with the option (``--group.field``)."""


def _fail(option: str, msg: str) -> RecipeConfigError:
    return RecipeConfigError(f"--{option}: {msg}")


def resolve_path(p: str) -> Path:
    """``~`` and ``$VARS`` expanded."""
    return Path(os.path.expandvars(os.path.expanduser(p)))

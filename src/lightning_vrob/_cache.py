"""The one place that says where lightning_vrob keeps files it makes or fetches once and reuses.

Everything cached (the Qwen3.5 tokenizer, the MobileNetV2 weights, generated demos) lives under
:func:`cache_root`: ``$VROB_CACHE`` if set, else ``~/.cache/lightning_vrob``. Written by hand because it is two
lines: ``platformdirs`` would add a dependency to return the same folder on Linux and a different one elsewhere.
"""

from __future__ import annotations

import os
from pathlib import Path

CACHE_ENV_VAR = "VROB_CACHE"


def cache_root() -> Path:
    """Root of lightning_vrob's cache: ``$VROB_CACHE`` if set, else ``~/.cache/lightning_vrob``."""
    env = os.environ.get(CACHE_ENV_VAR)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "lightning_vrob"


__all__ = ["CACHE_ENV_VAR", "cache_root"]

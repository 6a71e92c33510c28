"""Where ``model.backbone`` comes from (built in, a local folder, the Hugging Face cache or a download), checked
before anything is built so that a missing backbone fails at once, naming the option."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from lightning_vrob.recipe._common import _fail, resolve_path

__all__ = ["hf_cache_dir", "hub_offline", "locate_backbone", "probe_hub"]

_TRUTHY = ("1", "ON", "YES", "TRUE")


def hub_offline() -> bool:
    """Whether Hugging Face downloads are off (``HF_HUB_OFFLINE`` / ``TRANSFORMERS_OFFLINE``, read now)."""
    from huggingface_hub import constants

    env = any(os.environ.get(k, "").strip().upper() in _TRUTHY for k in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE"))
    return env or bool(constants.HF_HUB_OFFLINE)


def hf_cache_dir() -> Path:
    """The Hugging Face hub cache: ``$HF_HUB_CACHE``, else ``$HF_HOME/hub``, else huggingface_hub's default."""
    for key in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE"):
        if os.environ.get(key):
            return resolve_path(os.environ[key])
    if os.environ.get("HF_HOME"):
        return resolve_path(os.environ["HF_HOME"]) / "hub"
    from huggingface_hub import constants

    return Path(constants.HF_HUB_CACHE)


def probe_hub(repo_id: str, timeout: float = 10.0) -> str | None:
    """Ask the hub about ``repo_id`` once (no retries): None when it can be downloaded, else why not."""
    from huggingface_hub import constants, model_info
    from huggingface_hub.errors import RepositoryNotFoundError

    try:
        model_info(repo_id, timeout=timeout)
    except RepositoryNotFoundError as err:
        return f"the hub ({constants.ENDPOINT}) has no model {repo_id!r} ({type(err).__name__}; private: hf auth login)"
    except Exception as err:  # noqa: BLE001 - any failure to reach the hub means it cannot be downloaded now
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        return f"the hub ({constants.ENDPOINT}) is unreachable ({type(err).__name__}: {first[:200]})"
    return None


def _builtin_backbones() -> list[str]:
    from lightning_vrob.backbones import registered_backbones
    from lightning_vrob.module import TINY_QWEN

    return [TINY_QWEN, *registered_backbones()]


def locate_backbone(name: str) -> dict[str, Any]:
    """Where ``model.backbone`` comes from, checked before anything is built (no network access when it is
    built in, a local folder, in the local Hugging Face cache, or downloads are off).

    Returns:
        ``{"name": name, "source": ..., "path": ...}`` with source ``built-in`` (``tiny-qwen3.5``, ``cnn``,
        ``mobilenet``, registered backbones; path None), ``local path`` (a folder with ``config.json``),
        ``hf cache`` (a hub id whose config and weights are in the local cache,
        ``huggingface_hub.try_to_load_from_cache``; path: the cached snapshot) or ``download`` (a hub id the hub
        answers for: the build downloads it; path None).

    Raises:
        RecipeConfigError: naming ``--model.backbone``: a path that does not exist or is not a checkpoint folder,
            or a hub id that is not cached while ``HF_HUB_OFFLINE=1`` or the hub is unreachable.
    """
    builtins = _builtin_backbones()
    if name in builtins:
        return {"name": name, "source": "built-in", "path": None}
    expected = f"a checkpoint folder (config.json and weights), a Hugging Face hub id (org/name) or one of {builtins}"
    p = resolve_path(name)
    if p.is_dir():
        if not (p / "config.json").is_file():
            raise _fail("model.backbone", f"folder {str(p)!r} has no config.json; expected {expected}")
        return {"name": name, "source": "local path", "path": str(p)}
    if p.exists():
        raise _fail("model.backbone", f"{str(p)!r} is a file; expected {expected}")
    from huggingface_hub import try_to_load_from_cache
    from huggingface_hub.errors import HFValidationError
    from huggingface_hub.utils import validate_repo_id

    try:
        if name.startswith((".", "/", "~", "$")) or name.count("/") != 1:
            raise HFValidationError(name)
        validate_repo_id(name)
    except HFValidationError:
        raise _fail("model.backbone", f"{name!r} does not exist; expected {expected}") from None
    cache = hf_cache_dir()
    cached = try_to_load_from_cache(name, "config.json", cache_dir=cache)
    partial = False
    if isinstance(cached, str):
        snapshot = Path(cached).parent
        if any(snapshot.glob("*.safetensors")) or any(snapshot.glob("*.bin")):
            return {"name": name, "source": "hf cache", "path": str(snapshot)}
        partial = True
    fix = (
        f"download it once where the hub is reachable (hf download {name}), give a local checkpoint folder "
        f"(--model.backbone /path/to/folder) or use one of {builtins}"
    )
    if partial:
        where = f"is in the local Hugging Face cache ({str(cache)!r}) without its weights (an interrupted download?)"
    else:
        where = f"is a Hugging Face hub id that is not in the local Hugging Face cache ({str(cache)!r})"
    if hub_offline():
        raise _fail("model.backbone", f"{name!r} {where}, and HF_HUB_OFFLINE=1 forbids downloading it: {fix}")
    reason = probe_hub(name)
    if reason is not None:
        raise _fail("model.backbone", f"{name!r} {where}, and cannot be downloaded: {reason}; {fix}")
    return {"name": name, "source": "download", "path": None}

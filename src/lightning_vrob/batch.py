"""The batch contract shared by datasets, callbacks, the module and evaluation.

A batch is a plain ``dict``::

    batch["views"]       dict[str, Tensor]  {"third": (B,3,H,W), "wrist": (B,3,H,W)} float in [0, 1]
    batch["instruction"] list[str]          length B
    batch["actions"]     Tensor (B, T, A)   normalised action chunk (T = 8 by default)
    batch["proprio"]     Tensor (B, P)      optional

Images stay raw ``[0, 1]`` pixels until inside the module, so an attack's epsilon is in pixel units.
:func:`validate_batch` checks all of it and raises errors that name the key, what was expected and what
was received (:func:`validate_views`, :func:`validate_view` and :func:`validate_instruction` check the parts).
:func:`slice_batch`, :func:`concat_batches`, :func:`batch_to_device` and :func:`replace_views` make new contract
batches from old ones.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, NotRequired, TypedDict

import torch
from torch import Tensor

from lightning_vrob.conditions import VIEW_NAMES  # the one definition (importable without torch)

__all__ = [
    "VIEW_NAMES",
    "BatchContractError",
    "VLABatch",
    "batch_to_device",
    "concat_batches",
    "replace_views",
    "slice_batch",
    "validate_batch",
    "validate_instruction",
    "validate_view",
    "validate_views",
]


class VLABatch(TypedDict):
    """Typed view of the batch dict (documentation and static checking only)."""

    views: dict[str, Tensor]
    instruction: list[str]
    actions: Tensor
    proprio: NotRequired[Tensor]


class BatchContractError(ValueError):
    """A batch does not follow the contract; the message names the key, expected and received value."""


def _shape(t: Any) -> str:
    return str(tuple(t.shape)) if isinstance(t, Tensor) else type(t).__name__


def validate_view(x: Any, *, key: str = "view", batch_size: int | None = None, check_values: bool = True) -> int:
    """Validate one camera view and return its batch size: a float tensor (B, 3, H, W), finite, in [0, 1].

    The value check is one ``torch.aminmax`` pass and one device sync (NaN propagates into the minimum and the
    maximum, so the same two numbers tell NaN/inf and the range): cheap enough to run on every step of a callback
    that edits the views (:class:`~lightning_vrob.callbacks.FastATCallback`, ``ViewSwapCallback``).

    Args:
        x: the view.
        key: name used in error messages (e.g. ``views['third']``).
        batch_size: expected B, or None for any.
        check_values: also check the values (finite, in [0, 1]); False checks only type, shape and dtype, with no
            device sync (a backbone's ``forward``, which attacks call many times per step).

    Raises:
        BatchContractError: not a tensor, the wrong rank/channels/dtype/batch size, NaN/inf or values outside [0, 1].

    Example:
        >>> validate_view(torch.rand(2, 3, 8, 8), key="views['third']")
        2
        >>> validate_view(torch.rand(2, 3, 8, 8) * 255, key="views['third']")
        Traceback (most recent call last):
        ...
        lightning_vrob.batch.BatchContractError: views['third']: expected values in [0,1], got range [...]
    """
    if not isinstance(x, Tensor):
        raise BatchContractError(f"{key}: expected a Tensor (B,3,H,W), got {type(x).__name__}")
    if x.ndim != 4 or x.shape[1] != 3:
        raise BatchContractError(f"{key}: expected shape (B,3,H,W), got {_shape(x)}")
    if not x.is_floating_point():
        raise BatchContractError(
            f"{key}: expected a float tensor in [0,1], got dtype {x.dtype} (convert uint8 with x.float() / 255)"
        )
    if batch_size is not None and x.shape[0] != batch_size:
        raise BatchContractError(f"{key}: expected batch size {batch_size}, got {x.shape[0]} (shape {_shape(x)})")
    if check_values and x.numel():
        lo, hi = torch.stack(torch.aminmax(x.detach())).float().tolist()
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise BatchContractError(f"{key}: contains NaN or inf")
        if lo < 0.0 or hi > 1.0:
            raise BatchContractError(f"{key}: expected values in [0,1], got range [{lo:.4g}, {hi:.4g}]")
    return int(x.shape[0])


def validate_views(views: Any, *, key: str = "views", batch_size: int | None = None, check_values: bool = True) -> int:
    """Validate a views dict and return its batch size.

    Args:
        views: mapping with exactly the keys in :data:`VIEW_NAMES`, each a float tensor (B, 3, H, W) in [0, 1]
            (:func:`validate_view`).
        key: name used in error messages.
        batch_size: expected B, or None to infer it from the first view.
        check_values: also check the values (finite, in [0, 1]; one device sync per view), see :func:`validate_view`.

    Raises:
        BatchContractError: a view is missing, has the wrong rank/channels/dtype, values outside [0, 1] or
            a batch size that differs from the other view.
    """
    if not isinstance(views, Mapping):
        raise BatchContractError(
            f"{key}: expected dict[str, Tensor] with keys {VIEW_NAMES}, got {type(views).__name__}"
        )
    missing = [v for v in VIEW_NAMES if v not in views]
    if missing:
        raise BatchContractError(
            f"{key}: missing view(s) {missing}; expected keys {list(VIEW_NAMES)}, got {sorted(views)}"
        )
    extra = sorted(set(views) - set(VIEW_NAMES))
    if extra:
        raise BatchContractError(f"{key}: unexpected view(s) {extra}; expected keys {list(VIEW_NAMES)}")
    for name in VIEW_NAMES:
        batch_size = validate_view(
            views[name], key=f"{key}[{name!r}]", batch_size=batch_size, check_values=check_values
        )
    assert batch_size is not None
    return batch_size


def validate_instruction(instruction: Any, batch_size: int, *, key: str = "instruction") -> None:
    """Validate the instructions of a batch: a list (or tuple) of ``batch_size`` strings.

    Raises:
        BatchContractError: not a list/tuple (a single ``str`` included), the wrong length or a non-str entry.

    Example:
        >>> validate_instruction(["pick", "place"], 2)
        >>> validate_instruction("pick", 1)
        Traceback (most recent call last):
        ...
        lightning_vrob.batch.BatchContractError: instruction: expected list[str] of length 1, got str
    """
    if isinstance(instruction, str) or not isinstance(instruction, (list, tuple)):
        raise BatchContractError(f"{key}: expected list[str] of length {batch_size}, got {type(instruction).__name__}")
    if len(instruction) != batch_size:
        raise BatchContractError(f"{key}: expected {batch_size} strings (one per sample), got {len(instruction)}")
    bad = [i for i, s in enumerate(instruction) if not isinstance(s, str)]
    if bad:
        raise BatchContractError(f"{key}: expected str entries, entry {bad[0]} is {type(instruction[bad[0]]).__name__}")


def validate_batch(
    batch: Any,
    *,
    chunk_len: int | None = None,
    action_dim: int | None = None,
    proprio_dim: int | None = None,
    require_actions: bool = True,
) -> int:
    """Validate a batch dict against the contract and return its batch size B.

    Args:
        batch: the batch dict.
        chunk_len: expected T of ``actions`` (None: any).
        action_dim: expected A of ``actions`` (None: any).
        proprio_dim: expected P of ``proprio``; when given, ``proprio`` is required.
        require_actions: False for inference batches without targets.

    Raises:
        BatchContractError: with the key, the expected and the received shape/dtype/range.

    Example:
        >>> import torch
        >>> b = {"views": {"third": torch.rand(2, 3, 8, 8), "wrist": torch.rand(2, 3, 8, 8)},
        ...      "instruction": ["pick", "place"], "actions": torch.zeros(2, 8, 7)}
        >>> validate_batch(b, chunk_len=8)
        2
    """
    if not isinstance(batch, Mapping):
        raise BatchContractError(
            f"batch: expected a dict with keys views/instruction/actions, got {type(batch).__name__}"
        )
    if "views" not in batch:
        raise BatchContractError(f"batch: missing key 'views'; got keys {sorted(batch)}")
    b = validate_views(batch["views"])
    if "instruction" not in batch:
        raise BatchContractError(f"batch: missing key 'instruction'; got keys {sorted(batch)}")
    validate_instruction(batch["instruction"], b)
    if require_actions or "actions" in batch:
        if "actions" not in batch:
            raise BatchContractError(f"batch: missing key 'actions'; got keys {sorted(batch)}")
        a = batch["actions"]
        if not isinstance(a, Tensor) or a.ndim != 3:
            raise BatchContractError(f"actions: expected a Tensor (B,T,A) = ({b},T,A), got {_shape(a)}")
        if a.shape[0] != b:
            raise BatchContractError(f"actions: expected batch size {b}, got shape {_shape(a)}")
        if not a.is_floating_point():
            raise BatchContractError(f"actions: expected a float tensor, got dtype {a.dtype}")
        if chunk_len is not None and a.shape[1] != chunk_len:
            raise BatchContractError(f"actions: expected chunk length T={chunk_len}, got shape {_shape(a)}")
        if action_dim is not None and a.shape[2] != action_dim:
            raise BatchContractError(f"actions: expected action dim A={action_dim}, got shape {_shape(a)}")
        if not torch.isfinite(a).all():
            n = int((~torch.isfinite(a)).sum())
            raise BatchContractError(f"actions: contains {n} NaN/inf value(s)")
    if proprio_dim is not None and "proprio" not in batch:
        raise BatchContractError(f"batch: missing key 'proprio' (the module expects proprio dim {proprio_dim})")
    if "proprio" in batch and batch["proprio"] is not None:
        p = batch["proprio"]
        if not isinstance(p, Tensor) or p.ndim != 2 or p.shape[0] != b:
            raise BatchContractError(f"proprio: expected a Tensor (B,P) = ({b},P), got {_shape(p)}")
        if proprio_dim is not None and p.shape[1] != proprio_dim:
            raise BatchContractError(f"proprio: expected dim P={proprio_dim}, got shape {_shape(p)}")
        if not p.is_floating_point() or not torch.isfinite(p).all():
            raise BatchContractError(f"proprio: expected finite float values, got dtype {p.dtype}")
    return b


def replace_views(batch: Mapping[str, Any], views: Mapping[str, Tensor]) -> dict[str, Any]:
    """Shallow copy of ``batch`` with ``views`` replaced (other fields shared, not copied)."""
    out = dict(batch)
    out["views"] = dict(views)
    return out


def slice_batch(batch: Mapping[str, Any], i: int, j: int) -> dict[str, Any]:
    """Samples ``i:j`` of a contract batch (views, tensors with a batch dimension, lists); other values as they are.

    Example:
        >>> b = {"views": {"third": torch.rand(4, 3, 8, 8)}, "instruction": list("abcd"), "actions": torch.zeros(4, 8, 7)}
        >>> s = slice_batch(b, 1, 3)
        >>> s["instruction"], tuple(s["views"]["third"].shape), tuple(s["actions"].shape)
        (['b', 'c'], (2, 3, 8, 8), (2, 8, 7))
    """
    out: dict[str, Any] = {}
    for k, v in batch.items():
        if k == "views":
            out[k] = {n: t[i:j] for n, t in v.items()}
        elif isinstance(v, Tensor) and v.ndim > 0:
            out[k] = v[i:j]
        elif isinstance(v, (list, tuple)):
            out[k] = list(v[i:j])
        else:
            out[k] = v
    return out


def concat_batches(batches: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One contract batch from several (views and tensors concatenated, lists joined); the first's other values."""
    out: dict[str, Any] = {}
    for k, v in batches[0].items():
        if k == "views":
            out[k] = {n: torch.cat([b["views"][n] for b in batches]) for n in v}
        elif isinstance(v, Tensor):
            out[k] = torch.cat([b[k] for b in batches])
        elif isinstance(v, list):
            out[k] = [x for b in batches for x in b[k]]
        else:
            out[k] = v
    return out


_FLOAT32_OK = (torch.float32, torch.float64)


def batch_to_device(batch: Mapping[str, Any], device: torch.device, float32: bool = False) -> dict[str, Any]:
    """Normal (non-inference) copies on ``device``, views as float32 (uint8 views scaled by 1/255): safe for autograd
    even if the source was made in inference mode. With ``float32`` the other floating-point tensors (actions,
    proprio) in half precisions are cast to float32 as well."""
    out: dict[str, Any] = {}
    for k, v in batch.items():
        if k == "views":
            out[k] = {
                n: (t.float().div_(255.0) if t.dtype == torch.uint8 else t.float()).to(device).clone()
                for n, t in v.items()
            }
        elif isinstance(v, Tensor):
            v = v.float() if float32 and v.is_floating_point() and v.dtype not in _FLOAT32_OK else v
            out[k] = v.to(device).clone()
        else:
            out[k] = v
    return out

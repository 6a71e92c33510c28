"""Normalisation statistics for actions and proprioception.

:class:`ActionStats` holds per-dimension statistics of a vector feature (actions or proprio) computed over a
whole dataset, and maps values to and from the normalised space the policy is trained in:

- ``"bounds_q99"`` (OpenVLA / OpenVLA-OFT): ``[q01, q99] -> [-1, 1]``, clipped to ``[-1, 1]``.
- ``"bounds"``: the same with ``[min, max]``.
- ``"mean_std"``: ``(x - mean) / (std + eps)``.
- ``"none"``: identity (the statistics are still kept, for reporting).

Dimensions listed in ``unnormalized_dims`` (typically the gripper, already in ``{-1, +1}`` in LIBERO) pass
through unchanged in every mode. A dimension whose bounds coincide (a constant dimension) normalises to 0
and un-normalises to its constant value, as OpenVLA does.

The statistics are plain lists in :meth:`ActionStats.to_dict`, so a LightningModule can keep them in its
checkpoint (``on_save_checkpoint``) and :meth:`ActionStats.from_dict` restores them for
``predict_action_chunk``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args

import numpy as np
import torch
from torch import Tensor

NormMode = Literal["bounds_q99", "bounds", "mean_std", "none"]
NORM_MODES: tuple[str, ...] = get_args(NormMode)

ArrayT = TypeVar("ArrayT", np.ndarray, Tensor)

_FIELDS = ("mean", "std", "q01", "q99", "min", "max")


def check_norm_mode(mode: str, name: str = "normalization") -> str:
    """Return ``mode`` if it is a known normalisation mode, else raise ``ValueError`` naming ``name``."""
    if mode not in NORM_MODES:
        raise ValueError(f"{name}: expected one of {list(NORM_MODES)}, got {mode!r}")
    return mode


@dataclass
class ActionStats:
    """Per-dimension statistics of a vector feature and the normalisation they define.

    Args:
        mean: per-dimension mean, shape (D,).
        std: per-dimension standard deviation, shape (D,).
        q01: per-dimension 1st percentile, shape (D,).
        q99: per-dimension 99th percentile, shape (D,).
        min: per-dimension minimum, shape (D,).
        max: per-dimension maximum, shape (D,).
        mode: the normalisation mode, one of :data:`NORM_MODES`.
        unnormalized_dims: dimensions left untouched by :meth:`normalize` / :meth:`unnormalize`
            (negative indices allowed, e.g. ``(-1,)`` for the gripper).
        count: number of samples the statistics were computed from.
        eps: added to ``std`` and to the bounds' width to avoid division by zero.

    Raises:
        ValueError: unknown mode, fields of different lengths, or an ``unnormalized_dims`` entry out of range.

    Example:
        >>> import numpy as np
        >>> a = np.random.default_rng(0).uniform(-2, 2, size=(1000, 7)).astype(np.float32)
        >>> stats = ActionStats.compute(a, mode="bounds_q99", unnormalized_dims=(-1,))
        >>> y = stats.normalize(a)
        >>> bool(np.abs(y[:, :6]).max() <= 1.0), bool((y[:, 6] == a[:, 6]).all())  # gripper left raw
        (True, True)
        >>> stats2 = ActionStats.from_dict(stats.to_dict())
        >>> inside = a[:5] / 2  # within [q01, q99], so not clipped
        >>> bool(np.allclose(stats2.unnormalize(stats2.normalize(inside)), inside, atol=1e-5))
        True
    """

    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray
    min: np.ndarray
    max: np.ndarray
    mode: str = "bounds_q99"
    unnormalized_dims: tuple[int, ...] = ()
    count: int = 0
    eps: float = 1e-8
    _mask_cache: dict[str, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        check_norm_mode(self.mode, "mode")
        for name in _FIELDS:
            arr = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            setattr(self, name, arr)
        dims = {name: getattr(self, name).shape[0] for name in _FIELDS}
        if len(set(dims.values())) != 1:
            raise ValueError(f"ActionStats: all statistics must have the same length, got {dims}")
        d = self.dim
        norm_dims = []
        for i in self.unnormalized_dims:
            if not -d <= int(i) < d:
                raise ValueError(f"unnormalized_dims: index {i} out of range for dimension {d}")
            norm_dims.append(int(i) % d)
        self.unnormalized_dims = tuple(sorted(set(norm_dims)))
        self.count = int(self.count)
        self.eps = float(self.eps)

    # ------------------------------------------------------------------ construction
    @classmethod
    def compute(
        cls,
        values: np.ndarray | Tensor | Sequence[np.ndarray],
        mode: str = "bounds_q99",
        unnormalized_dims: Sequence[int] = (),
        eps: float = 1e-8,
    ) -> ActionStats:
        """Compute the statistics over all samples.

        Args:
            values: array (N, D), or a sequence of arrays (N_i, D) (e.g. one per episode) that are concatenated.
            mode: the normalisation mode the statistics will apply.
            unnormalized_dims: dimensions to leave unnormalised.
            eps: numerical guard.

        Raises:
            ValueError: no samples, wrong rank or non-finite values.
        """
        if isinstance(values, Tensor):
            arr = values.detach().cpu().double().numpy()
        elif isinstance(values, np.ndarray):
            arr = values.astype(np.float64, copy=False)
        else:
            parts = [np.asarray(v, dtype=np.float64) for v in values]
            if not parts:
                raise ValueError("ActionStats.compute: got an empty sequence of arrays")
            arr = np.concatenate(parts, axis=0)
        if arr.ndim != 2 or arr.shape[0] == 0:
            raise ValueError(f"ActionStats.compute: expected an array (N, D) with N >= 1, got shape {arr.shape}")
        if not np.isfinite(arr).all():
            raise ValueError(f"ActionStats.compute: {int((~np.isfinite(arr)).sum())} non-finite value(s)")
        return cls(
            mean=arr.mean(0),
            std=arr.std(0),
            q01=np.quantile(arr, 0.01, axis=0),
            q99=np.quantile(arr, 0.99, axis=0),
            min=arr.min(0),
            max=arr.max(0),
            mode=mode,
            unnormalized_dims=tuple(unnormalized_dims),
            count=arr.shape[0],
            eps=eps,
        )

    @classmethod
    def identity(cls, dim: int) -> ActionStats:
        """Statistics of dimension ``dim`` in mode ``"none"`` (normalisation is the identity)."""
        z, o = np.zeros(dim), np.ones(dim)
        return cls(mean=z, std=o, q01=-o, q99=o, min=-o, max=o, mode="none")

    def with_mode(self, mode: str, unnormalized_dims: Sequence[int] | None = None) -> ActionStats:
        """A copy with another normalisation mode (and optionally other unnormalised dimensions)."""
        dims = self.unnormalized_dims if unnormalized_dims is None else tuple(unnormalized_dims)
        return ActionStats(
            **{k: getattr(self, k).copy() for k in _FIELDS},
            mode=mode,
            unnormalized_dims=dims,
            count=self.count,
            eps=self.eps,
        )

    # ------------------------------------------------------------------ properties
    @property
    def dim(self) -> int:
        """Number of dimensions D."""
        return int(self.mean.shape[0])

    def _params(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(scale, offset, normalise mask, constant mask) with ``y = (x - offset) / scale`` (before clipping)."""
        if "params" in self._mask_cache:
            return self._mask_cache["params"]
        mask = np.ones(self.dim, dtype=bool)
        mask[list(self.unnormalized_dims)] = False
        const = np.zeros(self.dim, dtype=bool)
        if self.mode in ("bounds_q99", "bounds"):
            lo, hi = (self.q01, self.q99) if self.mode == "bounds_q99" else (self.min, self.max)
            scale = (hi - lo + self.eps) / 2.0
            offset = lo + scale
            const = hi == lo
        elif self.mode == "mean_std":
            scale = self.std + self.eps
            offset = self.mean.copy()
        else:
            scale, offset = np.ones(self.dim), np.zeros(self.dim)
            mask[:] = False
        scale = np.where(mask, scale, 1.0)
        offset = np.where(mask, offset, 0.0)
        const = const & mask
        self._mask_cache["params"] = (scale, offset, mask, const)
        return self._mask_cache["params"]

    def _checked_copy_if_none(self, x: ArrayT, what: str) -> ArrayT | None:
        """Check the last dimension of ``x``; in mode ``none`` (the identity map) return a copy of it, else None."""
        if x.shape[-1] != self.dim:
            raise ValueError(f"{what}: expected last dimension {self.dim}, got shape {tuple(x.shape)}")
        if self.mode == "none":
            return x.clone() if isinstance(x, Tensor) else np.array(x, copy=True)
        return None

    def _tensor_params(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, dict[str, Any]]:
        """:meth:`_params` as tensors on ``x``'s device, scale and offset in its float dtype (else float32), and
        those ``dtype``/``device`` keywords."""
        scale, offset, mask, const = self._params()
        kw = {"dtype": x.dtype if x.is_floating_point() else torch.float32, "device": x.device}
        s, o = torch.as_tensor(scale, **kw), torch.as_tensor(offset, **kw)
        m, c = torch.as_tensor(mask, device=x.device), torch.as_tensor(const, device=x.device)
        return s, o, m, c, kw

    # ------------------------------------------------------------------ mapping
    def normalize(self, x: ArrayT) -> ArrayT:
        """Map raw values (..., D) to the normalised space; numpy in, numpy out; torch in, torch out.

        Raises:
            ValueError: the last dimension of ``x`` is not D.
        """
        same = self._checked_copy_if_none(x, "normalize")
        if same is not None:
            return same
        clip = self.mode in ("bounds_q99", "bounds")
        if isinstance(x, Tensor):
            s, o, m, c, _ = self._tensor_params(x)
            y = (x - o) / s
            if clip:
                y = torch.where(m, y.clamp(-1.0, 1.0), y)
            return torch.where(c, torch.zeros_like(y), y)
        scale, offset, mask, const = self._params()
        xf = np.asarray(x)
        dtype = xf.dtype if np.issubdtype(xf.dtype, np.floating) else np.float32
        y = ((xf - offset) / scale).astype(dtype, copy=False)
        if clip:
            y = np.where(mask, np.clip(y, -1.0, 1.0), y)
        return np.where(const, 0.0, y).astype(dtype, copy=False)

    def unnormalize(self, y: ArrayT, clip: bool = False) -> ArrayT:
        """Map normalised values (..., D) back to raw values (inverse of :meth:`normalize` inside the bounds).

        Args:
            y: normalised values (numpy or torch).
            clip: for the bounds modes, clip ``y`` to ``[-1, 1]`` first (keeps outputs inside the data bounds).

        Raises:
            ValueError: the last dimension of ``y`` is not D.
        """
        same = self._checked_copy_if_none(y, "unnormalize")
        if same is not None:
            return same
        clip = clip and self.mode in ("bounds_q99", "bounds")
        lo = self.q01 if self.mode == "bounds_q99" else self.min
        if isinstance(y, Tensor):
            s, o, m, c, kw = self._tensor_params(y)
            yy = torch.where(m, y.clamp(-1.0, 1.0), y) if clip else y
            x = yy * s + o
            return torch.where(c, torch.as_tensor(lo, **kw).expand_as(x), x)
        scale, offset, mask, const = self._params()
        ya = np.asarray(y)
        dtype = ya.dtype if np.issubdtype(ya.dtype, np.floating) else np.float32
        if clip:
            ya = np.where(mask, np.clip(ya, -1.0, 1.0), ya)
        x = ya * scale + offset
        return np.where(const, lo, x).astype(dtype, copy=False)

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain-Python dict (lists and scalars): JSON- and checkpoint-friendly."""
        out: dict[str, Any] = {"mode": self.mode, "dim": self.dim}
        for k in _FIELDS:
            out[k] = [float(v) for v in getattr(self, k)]
        out["unnormalized_dims"] = list(self.unnormalized_dims)
        out["count"] = self.count
        out["eps"] = self.eps
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ActionStats:
        """Inverse of :meth:`to_dict`; missing optional fields take their defaults.

        Raises:
            ValueError: a required statistic is missing; the message names it and lists the keys found.
        """
        if isinstance(d, ActionStats):
            return d
        missing = [k for k in ("mean", "std") if k not in d]
        if missing:
            raise ValueError(f"ActionStats.from_dict: missing key(s) {missing}; got keys {sorted(d)}")
        mean = np.asarray(d["mean"], dtype=np.float64)
        std = np.asarray(d["std"], dtype=np.float64)
        lo_q = d.get("q01", d.get("min", mean - 3 * std))
        hi_q = d.get("q99", d.get("max", mean + 3 * std))
        return cls(
            mean=mean,
            std=std,
            q01=np.asarray(lo_q, dtype=np.float64),
            q99=np.asarray(hi_q, dtype=np.float64),
            min=np.asarray(d.get("min", lo_q), dtype=np.float64),
            max=np.asarray(d.get("max", hi_q), dtype=np.float64),
            mode=d.get("mode", "bounds_q99"),
            unnormalized_dims=tuple(d.get("unnormalized_dims", ())),
            count=int(np.asarray(d.get("count", 0)).reshape(-1)[0]) if d.get("count") is not None else 0,
            eps=float(d.get("eps", 1e-8)),
        )

    def save(self, path: str | Path) -> Path:
        """Write :meth:`to_dict` as JSON to ``path`` (parents created) and return the path."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(self.to_dict(), indent=2))
        return p

    @classmethod
    def load(cls, path: str | Path) -> ActionStats:
        """Read statistics written by :meth:`save`.

        Raises:
            FileNotFoundError: ``path`` does not exist.
        """
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"ActionStats.load: no statistics file at {str(p)!r}")
        return cls.from_dict(json.loads(p.read_text()))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ActionStats):
            return NotImplemented
        return (
            self.mode == other.mode
            and self.unnormalized_dims == other.unnormalized_dims
            and all(np.array_equal(getattr(self, k), getattr(other, k)) for k in _FIELDS)
            and math.isclose(self.eps, other.eps)
        )

    __hash__ = None  # type: ignore[assignment]


def as_action_stats(stats: ActionStats | Mapping[str, Any] | str | Path | None) -> ActionStats | None:
    """Accept statistics as an :class:`ActionStats`, a dict from :meth:`ActionStats.to_dict` or a JSON path."""
    if stats is None or isinstance(stats, ActionStats):
        return stats
    if isinstance(stats, (str, Path)):
        return ActionStats.load(stats)
    if isinstance(stats, Mapping):
        return ActionStats.from_dict(stats)
    raise TypeError(f"stats: expected ActionStats, dict or a JSON path, got {type(stats).__name__}")

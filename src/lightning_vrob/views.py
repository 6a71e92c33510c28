"""View-level transformations of the two camera streams: swap, black-out, gray-out, graded blur, sensor noise.

Pure functions on float ``[0, 1]`` image tensors ``(B, 3, H, W)`` and on views dicts
``{"third": (B, 3, H, W), "wrist": (B, 3, H, W)}``, deterministic given a ``torch.Generator``. They are used
for training (:class:`~lightning_vrob.callbacks.view_swap.ViewSwapCallback`), for the controlled view
interventions of the evaluation (``blackout_<view>``, ``gray_<view>``, ``swap_<view>``, ``blur_<view>_<s>``; the names are
parsed by :mod:`lightning_vrob.conditions`) and for the env-side Sensor
Noise shift (:func:`sensor_noise`, applied to the third-person image only, as LIBERO-Plus does).

Index draws (which view, which partner sample) are made on the generator's device and returned on the
CPU; image-sized work happens on the images' device.

Graded blur mapping (the paper reports strengths 0, 6 and 8 without a kernel): strength ``s`` is a
Gaussian blur with ``sigma = s / 2`` pixels at 224 px, scaled by ``H / 224`` for other image heights, and a
kernel of ``2 * ceil(3 * sigma) + 1`` taps per axis (separable, reflect padding); strength 0 is the
identity. So at 224 px strength 6 is ``sigma = 3`` (19 taps) and strength 8 is ``sigma = 4`` (25 taps).

Example:
    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> views = {"third": torch.rand(4, 3, 16, 16), "wrist": torch.rand(4, 3, 16, 16)}
    >>> new, chosen, perm = swap_views(views, g)
    >>> bool((perm != torch.arange(4)).all()), sorted(apply_intervention(views, "blur_wrist_6"))
    (True, ['third', 'wrist'])
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

# SENSOR_NOISE_KINDS is re-exported here (``lightning_vrob.views.SENSOR_NOISE_KINDS`` is public); conditions owns it
from lightning_vrob._checks import is_int, is_real
from lightning_vrob.conditions import SENSOR_NOISE_KINDS, VIEW_NAMES, Condition, parse_condition

__all__ = [
    "SENSOR_NOISE_KINDS",
    "apply_intervention",
    "blackout",
    "blur_sigma",
    "choose_views",
    "dropout_views",
    "gaussian_blur",
    "gray_out",
    "parse_intervention",
    "random_derangement",
    "sensor_noise",
    "substitute_view",
    "swap_views",
]

# ----------------------------------------------------------------------------------------------- helpers


def _view_order(views: Mapping[str, Tensor]) -> tuple[str, ...]:
    """View names in the canonical order: :data:`VIEW_NAMES` first, then any other key sorted."""
    known = tuple(v for v in VIEW_NAMES if v in views)
    return known + tuple(sorted(k for k in views if k not in VIEW_NAMES))


def _batch_size(views: Mapping[str, Tensor]) -> int:
    if not views:
        raise ValueError("views: expected a non-empty dict of (B,3,H,W) tensors, got an empty dict")
    sizes = {k: int(v.shape[0]) for k, v in views.items()}
    if len(set(sizes.values())) != 1:
        raise ValueError(f"views: all views must have the same batch size, got {sizes}")
    return next(iter(sizes.values()))


def _gen_device(generator: torch.Generator | None) -> torch.device:
    return torch.device("cpu") if generator is None else generator.device


def _as_batch(img: Tensor, name: str = "img") -> tuple[Tensor, bool]:
    if not isinstance(img, Tensor) or img.ndim not in (3, 4) or img.shape[-3] != 3:
        shape = tuple(img.shape) if isinstance(img, Tensor) else type(img).__name__
        raise ValueError(f"{name}: expected a float tensor (B,3,H,W) or (3,H,W), got {shape}")
    if not img.is_floating_point():
        raise ValueError(f"{name}: expected a float tensor in [0,1], got dtype {img.dtype}")
    return (img.unsqueeze(0), True) if img.ndim == 3 else (img, False)


# ------------------------------------------------------------------------------------------ swap/dropout


def random_derangement(n: int, generator: torch.Generator | None = None) -> Tensor:
    """A uniformly random derangement of ``range(n)`` (a permutation without fixed points), on the CPU.

    Rejection sampling of uniform permutations (``torch.randperm``): about ``e`` draws on average, exactly
    uniform over derangements.

    Args:
        n: size, >= 2 (no derangement of one element exists).
        generator: randomness (``None``: the global RNG).

    Raises:
        ValueError: if ``n < 2``.

    Example:
        >>> import torch
        >>> p = random_derangement(5, torch.Generator().manual_seed(0))
        >>> sorted(p.tolist()), bool((p != torch.arange(5)).all())
        ([0, 1, 2, 3, 4], True)
    """
    if not is_int(n, 2):
        raise ValueError(f"n: a derangement needs n >= 2 elements, got {n!r}")
    ident = torch.arange(n)
    while True:
        p = torch.randperm(n, generator=generator, device=_gen_device(generator)).cpu()
        if bool((p != ident).all()):
            return p


def _view_weights(prob_view: Mapping[str, float] | Sequence[float] | None, order: Sequence[str]) -> Tensor | None:
    if prob_view is None:
        return None
    if isinstance(prob_view, Mapping):
        unknown = sorted(set(prob_view) - set(order))
        if unknown:
            raise ValueError(f"prob_view: unknown view(s) {unknown}; views are {list(order)}")
        w = [float(prob_view.get(v, 0.0)) for v in order]
    else:
        w = [float(x) for x in prob_view]
        if len(w) != len(order):
            raise ValueError(f"prob_view: expected {len(order)} weights (one per view {list(order)}), got {len(w)}")
    if any(not math.isfinite(x) or x < 0 for x in w) or sum(w) <= 0:
        raise ValueError(f"prob_view: expected non-negative weights with a positive sum, got {prob_view!r}")
    return torch.tensor(w, dtype=torch.float64) / sum(w)


def choose_views(
    batch_size: int,
    num_views: int = len(VIEW_NAMES),
    generator: torch.Generator | None = None,
    prob_view: Mapping[str, float] | Sequence[float] | None = None,
    *,
    sample_prob: float = 1.0,
    view_names: Sequence[str] = VIEW_NAMES,
) -> Tensor:
    """For each sample, the index of the view to act on (into ``view_names``), or -1 to leave it alone.

    Args:
        batch_size: B.
        num_views: number of views to choose from.
        generator: randomness.
        prob_view: view weights (a mapping name -> weight or a sequence aligned with ``view_names``);
            ``None`` = uniform.
        sample_prob: probability that a sample is acted on at all (1.0 = every sample, the paper).
        view_names: names used to read a mapping ``prob_view``.

    Returns:
        Long tensor (B,) on the CPU.

    Example:
        >>> import torch
        >>> choose_views(6, generator=torch.Generator().manual_seed(0), prob_view={"wrist": 1.0}).tolist()
        [1, 1, 1, 1, 1, 1]
    """
    if not 0.0 <= float(sample_prob) <= 1.0:
        raise ValueError(f"sample_prob: expected a number in [0, 1], got {sample_prob!r}")
    order = tuple(view_names)[:num_views]
    w = _view_weights(prob_view, order)
    dev = _gen_device(generator)
    if w is None:
        chosen = torch.randint(0, num_views, (batch_size,), generator=generator, device=dev).cpu()
    else:
        chosen = torch.multinomial(w.to(dev), batch_size, replacement=True, generator=generator).cpu()
    if sample_prob < 1.0:
        keep = torch.rand(batch_size, generator=generator, device=dev).cpu() < sample_prob
        chosen = torch.where(keep, chosen, torch.full_like(chosen, -1))
    return chosen


def swap_views(
    views: Mapping[str, Tensor],
    generator: torch.Generator | None = None,
    prob_view: Mapping[str, float] | Sequence[float] | None = None,
    *,
    sample_prob: float = 1.0,
) -> tuple[dict[str, Tensor], Tensor, Tensor]:
    """View Swap (paper Sec. 5.1): replace one view of each sample by the same view of another sample.

    For each sample ``i`` a view ``s`` is drawn (uniformly by default) and ``x_i^s`` becomes ``x_sigma(i)^s``
    where ``sigma`` is a random derangement of the minibatch, so no sample keeps its own view; the other
    view of the sample is unchanged (bit-identical). Instruction, proprio and actions are not touched (they
    are not passed in).

    Args:
        views: ``{name: (B, 3, H, W)}``, B >= 2.
        generator: randomness of the view choice and the derangement.
        prob_view: view weights (see :func:`choose_views`); ``None`` = uniform.
        sample_prob: fraction of samples that get a swap (1.0 = all, the paper).

    Returns:
        ``(new_views, chosen, perm)``: a new views dict (new tensors), the chosen view index per sample into
        the canonical view order (``"third"`` = 0, ``"wrist"`` = 1; -1 = not swapped), and the derangement
        ``sigma`` (B,); index tensors on the CPU.

    Raises:
        ValueError: B < 2 (a swap is impossible) or inconsistent batch sizes.

    Example:
        >>> import torch
        >>> v = {"third": torch.arange(3.0).view(3, 1, 1, 1).expand(3, 3, 2, 2),
        ...      "wrist": 10 + torch.arange(3.0).view(3, 1, 1, 1).expand(3, 3, 2, 2)}
        >>> new, chosen, perm = swap_views(v, torch.Generator().manual_seed(1))
        >>> [int(new["third"][i, 0, 0, 0] if chosen[i] == 0 else new["wrist"][i, 0, 0, 0] - 10) == int(perm[i])
        ...  for i in range(3)]
        [True, True, True]
    """
    order = _view_order(views)
    b = _batch_size(views)
    if b < 2:
        raise ValueError(f"views: View Swap needs a batch of at least 2 samples, got batch size {b}")
    chosen = choose_views(b, len(order), generator, prob_view, sample_prob=sample_prob, view_names=order)
    perm = random_derangement(b, generator)
    out: dict[str, Tensor] = {}
    rows = torch.arange(b)
    for i, name in enumerate(order):
        x = views[name]
        src = torch.where(chosen == i, perm, rows)  # row i takes sample perm[i] where view i was chosen
        out[name] = x.index_select(0, src.to(x.device, non_blocking=True))  # one gather per view
    return out, chosen, perm


def dropout_views(
    views: Mapping[str, Tensor],
    generator: torch.Generator | None = None,
    prob_view: Mapping[str, float] | Sequence[float] | None = None,
    *,
    sample_prob: float = 1.0,
    fill: Literal["black", "noise"] = "black",
) -> tuple[dict[str, Tensor], Tensor]:
    """View Dropout (the paper's matched baseline): replace one view of each sample by black or noise.

    Args:
        views: ``{name: (B, 3, H, W)}``.
        generator: randomness of the view choice (and of the noise).
        prob_view: view weights; ``None`` = uniform.
        sample_prob: fraction of samples that lose a view.
        fill: ``"black"`` (zeros, the paper's View Dropout) or ``"noise"`` (i.i.d. ``U(0, 1)`` pixels).

    Returns:
        ``(new_views, chosen)`` as in :func:`swap_views`.

    Example:
        >>> import torch
        >>> new, chosen = dropout_views({"third": torch.ones(2, 3, 2, 2), "wrist": torch.ones(2, 3, 2, 2)},
        ...                             torch.Generator().manual_seed(0))
        >>> [float(new["third" if c == 0 else "wrist"][i].sum()) for i, c in enumerate(chosen.tolist())]
        [0.0, 0.0]
    """
    if fill not in ("black", "noise"):
        raise ValueError(f"fill: expected 'black' or 'noise', got {fill!r}")
    order = _view_order(views)
    b = _batch_size(views)
    chosen = choose_views(b, len(order), generator, prob_view, sample_prob=sample_prob, view_names=order)
    out: dict[str, Tensor] = {}
    for i, name in enumerate(order):
        x = views[name]
        mask = (chosen == i).to(x.device, non_blocking=True).view(-1, *([1] * (x.ndim - 1)))
        if fill == "black":
            repl = torch.zeros((), dtype=x.dtype, device=x.device)
        else:
            repl = torch.rand(x.shape, generator=generator, device=_gen_device(generator), dtype=x.dtype).to(x.device)
        out[name] = torch.where(mask, repl, x)
    return out, chosen


def blackout(views: Mapping[str, Tensor], view: str, value: float = 0.0) -> dict[str, Tensor]:
    """Replace ``view`` of every sample by a constant image (black by default); other views are shared.

    Raises:
        ValueError: unknown view.

    Example:
        >>> import torch
        >>> out = blackout({"third": torch.rand(1, 3, 2, 2), "wrist": torch.rand(1, 3, 2, 2)}, "third")
        >>> float(out["third"].abs().sum())
        0.0
    """
    if view not in views:
        raise ValueError(f"view: unknown view {view!r}; views are {list(_view_order(views))}")
    out = dict(views)
    out[view] = torch.full_like(views[view], float(value))
    return out


# ------------------------------------------------------------------------------------------- graded blur


def blur_sigma(strength: float, height: int) -> float:
    """The Gaussian sigma (pixels) of blur ``strength`` on images of height ``height``: ``s / 2 * H / 224``.

    Example:
        >>> blur_sigma(6, 224), blur_sigma(8, 112)
        (3.0, 2.0)
    """
    if not is_real(strength, 0):
        raise ValueError(f"strength: expected a finite number >= 0, got {strength!r}")
    return float(strength) / 2.0 * height / 224.0


def _gaussian_kernel1d(sigma: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    radius = int(math.ceil(3.0 * sigma))
    x = torch.arange(-radius, radius + 1, dtype=torch.float64)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return (k / k.sum()).to(device=device, dtype=dtype)


def _blur_sigma_px(x: Tensor, sigma: float) -> Tensor:
    """Separable Gaussian blur of (B, C, H, W) with ``sigma`` pixels (kernel ``2 ceil(3 sigma) + 1``)."""
    if sigma <= 0:
        return x.clone()
    k = _gaussian_kernel1d(sigma, x.dtype, x.device)
    r = (k.numel() - 1) // 2
    c = x.shape[1]
    h, w = x.shape[-2:]
    mode = "reflect" if r < min(h, w) else "replicate"
    y = F.pad(x, (r, r, 0, 0), mode=mode)
    y = F.conv2d(y, k.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    y = F.pad(y, (0, 0, r, r), mode=mode)
    y = F.conv2d(y, k.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)
    return y


def gaussian_blur(img: Tensor, strength: float) -> Tensor:
    """Graded blur of the paper's view interventions (see the module docstring for the mapping).

    Args:
        img: (B, 3, H, W) or (3, H, W) float in ``[0, 1]``.
        strength: the paper's blur strength (0, 6, 8 by default); 0 returns an unchanged copy.

    Returns:
        A new tensor of the same shape and dtype, in ``[0, 1]``.

    Example:
        >>> import torch
        >>> x = torch.rand(1, 3, 32, 32)
        >>> torch.equal(gaussian_blur(x, 0), x), bool(gaussian_blur(x, 8).std() < x.std())
        (True, True)
    """
    x, squeezed = _as_batch(img)
    y = _blur_sigma_px(x, blur_sigma(strength, x.shape[-2])).clamp_(0.0, 1.0)
    return y.squeeze(0) if squeezed else y


# ------------------------------------------------------------------------------------- interventions


def gray_out(views: Mapping[str, Tensor], view: str) -> dict[str, Tensor]:
    """Replace ``view`` of every sample by its own mean colour (per image, per channel); other views are shared.

    The gray-out removes every piece of spatial information of the view, like a black-out, but keeps its
    average brightness and colour, so the policy does not see the out-of-distribution contrast of a black
    frame it never trained on. A success rate that collapses under black-out but not under gray-out is a
    reaction to the black frame rather than reliance on the view's content.

    Raises:
        ValueError: unknown view or a malformed image.

    Example:
        >>> import torch
        >>> x = torch.rand(2, 3, 4, 4)
        >>> out = gray_out({"third": x, "wrist": torch.rand(2, 3, 4, 4)}, "third")
        >>> bool(torch.allclose(out["third"].mean(dim=(2, 3)), x.mean(dim=(2, 3)))), float(out["third"].std(dim=(2, 3)).max())
        (True, 0.0)
    """
    if view not in views:
        raise ValueError(f"view: unknown view {view!r}; views are {list(_view_order(views))}")
    x, squeezed = _as_batch(views[view], f"views[{view!r}]")
    gray = x.mean(dim=(-2, -1), keepdim=True, dtype=torch.float64).to(x.dtype).expand_as(x).clone()
    out = dict(views)
    out[view] = gray.squeeze(0) if squeezed else gray
    return out


def substitute_view(views: Mapping[str, Tensor], view: str, substitute: Tensor | None) -> dict[str, Tensor]:
    """Replace ``view`` by ``substitute`` (resized, anti-aliased, when its H, W differ); other views are shared.

    Raises:
        ValueError: unknown view, or ``substitute`` missing or not of the view's batch size and channels.

    Example:
        >>> import torch
        >>> v = {"third": torch.rand(2, 3, 8, 8), "wrist": torch.rand(2, 3, 8, 8)}
        >>> out = substitute_view(v, "wrist", torch.ones(2, 3, 4, 4))
        >>> tuple(out["wrist"].shape), float(out["wrist"].min()), out["third"] is v["third"]
        ((2, 3, 8, 8), 1.0, True)
    """
    if view not in views:
        raise ValueError(f"view: unknown view {view!r}; views are {list(_view_order(views))}")
    x, squeezed = _as_batch(views[view], f"views[{view!r}]")
    if not isinstance(substitute, Tensor):
        raise ValueError(
            f"substitute: swap_{view} needs the replacement frames (a tensor like views[{view!r}]), got "
            f"{type(substitute).__name__}"
        )
    sub = substitute.unsqueeze(0) if squeezed and substitute.dim() == 3 else substitute
    if sub.dim() != 4 or sub.shape[:2] != x.shape[:2]:
        raise ValueError(
            f"substitute: expected shape ({x.shape[0]}, {x.shape[1]}, H, W) for views[{view!r}] of shape "
            f"{tuple(views[view].shape)}, got {tuple(substitute.shape)}"
        )
    sub = sub.to(device=x.device, dtype=x.dtype)
    if sub.shape[-2:] != x.shape[-2:]:
        sub = F.interpolate(sub, size=tuple(x.shape[-2:]), mode="bilinear", align_corners=False, antialias=True)
    out = dict(views)
    out[view] = sub.squeeze(0) if squeezed else sub
    return out


def parse_intervention(condition: str) -> Condition:
    """:func:`lightning_vrob.conditions.parse_condition`, restricted to what :func:`apply_intervention` applies.

    Accepts ``clean`` and the view interventions (``blackout_<view>``, ``gray_<view>``, ``swap_<view>``,
    ``blur_<view>_<s>``);
    kept as the validation entry point of the rollout runner.

    Raises:
        ValueError: the name is not ``clean`` or a view intervention (the message names it and lists the valid
            forms; env shifts such as ``camera`` are applied by the simulator, not here).

    Example:
        >>> parse_intervention("blur_third_6")
        Condition(name='blur_third_6', kind='blur', view='third', strength=6.0, axis=None)
    """
    try:
        cond = parse_condition(condition)
    except ValueError:
        cond = None
    if cond is None or not (cond.kind == "clean" or cond.is_view_intervention):
        raise ValueError(
            f"condition: unknown view intervention {condition!r}; expected 'clean', "
            + ", ".join(f"'{k}_{v}'" for k in ("blackout", "gray", "swap") for v in VIEW_NAMES)
            + f", or 'blur_<view>_<strength>' with view in {list(VIEW_NAMES)} "
            "(env shifts such as 'camera' or 'noise' are applied by the simulator)"
        )
    return cond


def apply_intervention(
    views: Mapping[str, Tensor], condition: str, substitute: Tensor | None = None
) -> dict[str, Tensor]:
    """Apply a view intervention to the policy's observation; the other view is passed through unchanged.

    ``blackout_<view>`` zeros the view (:func:`blackout`), ``gray_<view>`` replaces it by its per-image,
    per-channel mean colour (:func:`gray_out`), ``swap_<view>`` replaces it by ``substitute`` (the same camera's
    frame of another episode, resized to the view's size when it differs), ``blur_<view>_<s>`` blurs it with
    strength ``s`` (:func:`gaussian_blur`), ``clean`` changes nothing.

    Args:
        views: ``{"third": (B, 3, H, W), "wrist": (B, 3, H, W)}`` (or (3, H, W) images).
        condition: ``clean`` or a view intervention of :mod:`lightning_vrob.conditions`.
        substitute: for ``swap_<view>`` only: the replacement frames, shaped like the view (any H, W).

    Returns:
        A new dict; untouched views are the same tensor objects.

    Raises:
        ValueError: unknown condition (named in the message), view missing from ``views``, ``swap_<view>`` without
            a ``substitute`` of the view's batch and channels (or one given to another condition).

    Example:
        >>> import torch
        >>> v = {"third": torch.rand(2, 3, 8, 8), "wrist": torch.rand(2, 3, 8, 8)}
        >>> out = apply_intervention(v, "blackout_wrist")
        >>> out["third"] is v["third"], float(out["wrist"].sum())
        (True, 0.0)
    """
    iv = parse_intervention(condition)
    if substitute is not None and iv.kind != "swap":
        raise ValueError(f"substitute: only a swap_<view> condition takes one, got it with {condition!r}")
    if iv.kind == "clean":
        return dict(views)
    assert iv.view is not None
    if iv.view not in views:
        raise ValueError(f"views: condition {condition!r} needs view {iv.view!r}; got views {sorted(views)}")
    if iv.kind == "blackout":
        return blackout(views, iv.view)
    if iv.kind == "gray":
        return gray_out(views, iv.view)
    if iv.kind == "swap":
        return substitute_view(views, iv.view, substitute)
    out = dict(views)
    assert iv.strength is not None
    out[iv.view] = gaussian_blur(views[iv.view], iv.strength)
    return out


# -------------------------------------------------------------------------------------- sensor noise

# Parameters follow the ImageNet-C definitions (Hendrycks & Dietterich 2019) at 224 px; spatial sizes are
# scaled by H / 224.
_GAUSS_STD = (0.08, 0.12, 0.18, 0.26, 0.38)
_MOTION = ((10, 3), (15, 5), (15, 8), (15, 12), (20, 15))  # (radius px, sigma px)
_ZOOM = ((1.0, 1.11, 0.01), (1.0, 1.16, 0.01), (1.0, 1.21, 0.02), (1.0, 1.26, 0.02), (1.0, 1.31, 0.03))
_FOG = ((1.5, 2.0), (2.0, 2.0), (2.5, 1.7), (2.5, 1.5), (3.0, 1.4))  # (strength, octave decay)
_GLASS = ((0.7, 1, 2), (0.9, 2, 1), (1.0, 2, 3), (1.1, 3, 2), (1.5, 4, 2))  # (sigma px, max shift px, iters)


def _rand(shape: Sequence[int], like: Tensor, generator: torch.Generator | None) -> Tensor:
    return torch.rand(tuple(shape), generator=generator, device=_gen_device(generator), dtype=like.dtype).to(
        like.device
    )


def _identity_grid(b: int, h: int, w: int, like: Tensor) -> Tensor:
    theta = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=like.dtype, device=like.device)
    return F.affine_grid(theta.expand(b, 2, 3), [b, 3, h, w], align_corners=False)


def _motion_blur(x: Tensor, severity: int, generator: torch.Generator | None) -> Tensor:
    b, _, h, w = x.shape
    radius, sigma = _MOTION[severity - 1]
    scale = h / 224.0
    n_taps = max(1, round(radius * scale)) + 1
    sigma = sigma * scale
    angle = (_rand([b], x, generator) * 90.0 - 45.0) * (math.pi / 180.0)  # U(-45, 45) degrees per image
    base = _identity_grid(b, h, w, x)
    d = torch.arange(n_taps, dtype=x.dtype, device=x.device)
    weights = torch.exp(-0.5 * (d / max(sigma, 1e-6)) ** 2)
    weights = weights / weights.sum()
    # unit step in normalised grid coordinates along the blur direction, per image
    step = torch.stack([torch.cos(angle) * 2.0 / w, torch.sin(angle) * 2.0 / h], dim=-1).view(b, 1, 1, 2)
    out = torch.zeros_like(x)
    for k in range(n_taps):
        grid = base + step * d[k]
        out = out + weights[k] * F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out


def _zoom_blur(x: Tensor, severity: int) -> Tensor:
    b, _, h, w = x.shape
    start, stop, step = _ZOOM[severity - 1]
    zooms = torch.arange(start, stop, step, dtype=torch.float64).tolist()
    out = x.clone()
    for z in zooms:
        theta = torch.tensor([[1.0 / z, 0.0, 0.0], [0.0, 1.0 / z, 0.0]], dtype=x.dtype, device=x.device)
        grid = F.affine_grid(theta.expand(b, 2, 3), [b, 3, h, w], align_corners=False)
        out = out + F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out / (len(zooms) + 1)


def _fractal(b: int, h: int, w: int, decay: float, like: Tensor, generator: torch.Generator | None) -> Tensor:
    """Multi-octave value noise in [0, 1], shape (B, 1, H, W): a torch stand-in for the plasma fractal."""
    size = max(h, w)
    n_oct = max(1, int(math.ceil(math.log2(size))))
    total = torch.zeros(b, 1, h, w, dtype=like.dtype, device=like.device)
    amp = 1.0
    for o in range(n_oct):
        g = 2 ** (o + 1) + 1
        noise = _rand([b, 1, g, g], like, generator) - 0.5
        total = total + amp * F.interpolate(noise, size=(h, w), mode="bicubic", align_corners=True)
        amp /= decay
    lo = total.amin(dim=(2, 3), keepdim=True)
    hi = total.amax(dim=(2, 3), keepdim=True)
    return (total - lo) / (hi - lo + 1e-12)


def _fog(x: Tensor, severity: int, generator: torch.Generator | None) -> Tensor:
    b, _, h, w = x.shape
    strength, decay = _FOG[severity - 1]
    max_val = x.amax(dim=(1, 2, 3), keepdim=True)
    y = x + strength * _fractal(b, h, w, decay, x, generator)
    return y * max_val / (max_val + strength)


def _glass_blur(x: Tensor, severity: int, generator: torch.Generator | None) -> Tensor:
    b, c, h, w = x.shape
    sigma, max_delta, iters = _GLASS[severity - 1]
    scale = h / 224.0
    sigma *= scale
    max_delta = max(1, round(max_delta * scale))
    y = _blur_sigma_px(x, sigma)
    rows = torch.arange(h, device=x.device).view(1, h, 1)
    cols = torch.arange(w, device=x.device).view(1, 1, w)
    for _ in range(iters):
        # every pixel takes the value of a random neighbour within +-max_delta (a vectorised local shuffle)
        dy = torch.floor(_rand([b, h, w], x, generator) * (2 * max_delta + 1)).long() - max_delta
        dx = torch.floor(_rand([b, h, w], x, generator) * (2 * max_delta + 1)).long() - max_delta
        src = (rows + dy).clamp(0, h - 1) * w + (cols + dx).clamp(0, w - 1)
        y = y.flatten(2).gather(2, src.flatten(1).unsqueeze(1).expand(b, c, h * w)).view(b, c, h, w)
    return _blur_sigma_px(y, sigma)


def sensor_noise(img: Tensor, kind: str, severity: int, generator: torch.Generator | None = None) -> Tensor:
    """Camera-sensor corruption of an image (the env-side Sensor Noise shift, third-person view only).

    ImageNet-C style families with its parameters at 224 px (spatial sizes scaled by ``H / 224``):

    - ``gaussian``: additive ``N(0, s^2)``, ``s`` in (0.08, 0.12, 0.18, 0.26, 0.38);
    - ``motion_blur``: a one-sided line blur at a random angle in (-45, 45) degrees, Gaussian-weighted taps
      (radius, sigma) in ((10, 3), (15, 5), (15, 8), (15, 12), (20, 15)) px;
    - ``zoom_blur``: the mean of the image and its centre zooms by factors 1..1.11 up to 1..1.31;
    - ``fog``: multi-octave value noise (a stand-in for the plasma fractal) of strength 1.5..3, then rescaled;
    - ``glass_blur``: Gaussian blur, ``iters`` rounds of random local pixel displacement within ``+-d`` px,
      blur again; (sigma, d, iters) in ((0.7, 1, 2), (0.9, 2, 1), (1, 2, 3), (1.1, 3, 2), (1.5, 4, 2)).

    Args:
        img: (B, 3, H, W) or (3, H, W) float in ``[0, 1]``.
        kind: one of :data:`SENSOR_NOISE_KINDS`.
        severity: 1..5.
        generator: randomness (Gaussian noise, motion angle, fog, glass displacements); ``zoom_blur`` is
            deterministic.

    Returns:
        A new tensor of the same shape, clamped to ``[0, 1]``.

    Raises:
        ValueError: unknown ``kind``, ``severity`` outside 1..5 or a malformed image.

    Example:
        >>> import torch
        >>> x = torch.rand(2, 3, 32, 32)
        >>> y = sensor_noise(x, "fog", 3, torch.Generator().manual_seed(0))
        >>> y.shape == x.shape and 0 <= float(y.min()) and float(y.max()) <= 1
        True
    """
    if kind not in SENSOR_NOISE_KINDS:
        raise ValueError(f"kind: expected one of {list(SENSOR_NOISE_KINDS)}, got {kind!r}")
    if not is_int(severity, 1, 5):
        raise ValueError(f"severity: expected an int in 1..5, got {severity!r}")
    x, squeezed = _as_batch(img)
    if kind == "gaussian":
        noise = torch.randn(x.shape, generator=generator, device=_gen_device(generator), dtype=x.dtype).to(x.device)
        y = x + _GAUSS_STD[severity - 1] * noise
    elif kind == "motion_blur":
        y = _motion_blur(x, severity, generator)
    elif kind == "zoom_blur":
        y = _zoom_blur(x, severity)
    elif kind == "fog":
        y = _fog(x, severity, generator)
    else:
        y = _glass_blur(x, severity, generator)
    y = y.clamp(0.0, 1.0)
    return y.squeeze(0) if squeezed else y

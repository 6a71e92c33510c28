"""Pixel-space attacks on the two camera views: FGSM with random start (Fast-AT) and PGD.

Pure functions shared by :class:`~lightning_vrob.callbacks.fast_at.FastATCallback` (training) and the offline
view-reliance probe (evaluation). They follow torchattacks' conventions:

- the views are raw ``[0, 1]`` pixels ``(B, 3, H, W)``, so ``eps`` is in pixel units (``1/255`` = one grey level);
- inputs are detached and never modified in place; the result is detached;
- gradients come from ``torch.autograd.grad`` with respect to the perturbation only, so parameter ``.grad``
  is never touched (no leak into accumulated gradients, no DDP gradient hooks fire);
- each step is projected onto the ``eps``-ball of its view, then ``x + delta`` is clamped to ``[0, 1]``.

Each view has its own ball (``eps`` may be a per-view dict); with ``target_views=("third", "wrist")`` the two
views are perturbed jointly (one forward/backward serves both), as in the paper. For ``norm="l2"`` the ball,
the step normalisation and the projection are per sample and per view.

``loss_fn`` is any ``Callable[[dict[str, Tensor]], Tensor]`` mapping a views dict to a scalar loss, e.g.
``lambda v: module.action_loss(replace_views(batch, v))``. The functions do not change the model's
train/eval mode and do not enter autocast: the caller decides both (the callback runs them inside the
trainer's precision context in the module's training mode; the probe in training mode and float32 by default).

Example:
    >>> import torch
    >>> w = torch.randn(1, 3, 4, 4)
    >>> views = {"third": torch.full((2, 3, 4, 4), 0.5), "wrist": torch.full((2, 3, 4, 4), 0.5)}
    >>> loss_fn = lambda v: (v["third"] * w).sum() + v["wrist"].sum()
    >>> adv = fgsm_rs(loss_fn, views, 8 / 255, alpha=16 / 255, target_views=("third",))
    >>> torch.allclose(adv["third"] - views["third"], 8 / 255 * w.sign().expand(2, -1, -1, -1))
    True
    >>> torch.equal(adv["wrist"], views["wrist"])
    True
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from lightning_vrob._checks import is_int, is_real
from lightning_vrob._registry import NameRegistry
from lightning_vrob.conditions import VIEW_NAMES

Norm = Literal["linf", "l2"]
NORMS: tuple[str, ...] = ("linf", "l2")
LossFn = Callable[[dict[str, Tensor]], Tensor]

VIEW_SETS: dict[str, tuple[str, ...]] = {"both": VIEW_NAMES, "third": ("third",), "wrist": ("wrist",)}
"""Names accepted for ``target_views`` / the callback's ``views`` argument and the views they select."""

_TINY = 1e-12


Attack = Callable[..., dict[str, Tensor]]
"""What :class:`~lightning_vrob.callbacks.fast_at.FastATCallback` calls to perturb a batch's views, with the signature
of :func:`pgd` less ``random_init``: ``attack(loss_fn, views, eps, steps, *, alpha, norm, target_views, generator,
loss_scale) -> views``, following the rules of this module's docstring."""

_ATTACKS: NameRegistry[Attack] = NameRegistry("register_attack", "a function")


def register_attack(name: str) -> Callable[[Attack], Attack]:
    """Decorator: make ``FastATCallback(attack=name)`` (and :func:`get_attack`) use the decorated function.

    The function takes the arguments of :data:`Attack`. Registering the same function again is a no-op.

    Raises:
        ValueError: ``name`` is not a non-empty string, or another function has it already.
        TypeError: the decorated object is not callable.

    Example::

        @register_attack("pgd_zero_start")
        def pgd_zero_start(loss_fn, views, eps, steps, **kwargs):
            return pgd(loss_fn, views, eps, steps, random_init=False, **kwargs)

        FastATCallback(attack="pgd_zero_start", steps=3)

    >>> get_attack("pgd") is pgd
    True
    """
    return _ATTACKS.decorator(name)


def registered_attacks() -> dict[str, Attack]:
    """Attack name -> function, in registration order (a copy); ``"pgd"`` (:func:`pgd`) is built in."""
    return _ATTACKS.copy()


def get_attack(name: str) -> Attack:
    """The attack registered as ``name``.

    Raises:
        ValueError: no attack has that name (the message names ``attack`` and lists the registered ones).
    """
    return _ATTACKS.get(name, "attack")


def resolve_target_views(target_views: str | Sequence[str], available: Sequence[str] = VIEW_NAMES) -> tuple[str, ...]:
    """Turn ``"both" | "third" | "wrist"`` or a sequence of view names into a tuple of view names.

    Raises:
        ValueError: unknown name, empty selection or a view not in ``available``.

    Example:
        >>> resolve_target_views("both"), resolve_target_views(["wrist"])
        (('third', 'wrist'), ('wrist',))
    """
    if isinstance(target_views, str):
        if target_views not in VIEW_SETS:
            raise ValueError(
                f"target_views: expected one of {sorted(VIEW_SETS)} or a list of views, got {target_views!r}"
            )
        names = VIEW_SETS[target_views]
    else:
        names = tuple(target_views)
    if not names:
        raise ValueError("target_views: expected at least one view, got an empty selection")
    unknown = [v for v in names if v not in available]
    if unknown:
        raise ValueError(f"target_views: unknown view(s) {unknown}; available views are {list(available)}")
    if len(set(names)) != len(names):
        raise ValueError(f"target_views: duplicate view names in {list(names)}")
    return tuple(names)


def _real_scalar(x: object) -> object:
    """A 0-d real-valued tensor as its Python number (anything else unchanged), so one check covers both."""
    if isinstance(x, Tensor) and x.ndim == 0 and not x.is_complex() and x.dtype != torch.bool:
        return x.item()
    return x


def _describe(x: object) -> str:
    if isinstance(x, Tensor):
        return f"a Tensor of shape {tuple(x.shape)} and dtype {x.dtype}"
    return f"{type(x).__name__} {x!r}"


def resolve_eps(eps: float | Mapping[str, float], target_views: Sequence[str]) -> dict[str, float]:
    """Per-view budgets: a number is shared by all ``target_views``; a mapping must cover each of them.

    A budget is a real number: an ``int``, a ``float``, a numpy scalar (``np.float32(2 / 255)``) or a 0-d tensor
    (``torch.tensor(2 / 255)``); the result holds Python floats.

    Raises:
        ValueError: a budget that is not a real number (the message says its type), is negative or not finite, or a
            target view missing from the mapping.

    Example:
        >>> resolve_eps(0.01, ("third", "wrist"))
        {'third': 0.01, 'wrist': 0.01}
        >>> import numpy as np
        >>> resolve_eps({"third": np.float32(0.5), "wrist": torch.tensor(0.25)}, ("third", "wrist"))
        {'third': 0.5, 'wrist': 0.25}
        >>> resolve_eps("0.01", ("third",))
        Traceback (most recent call last):
        ...
        ValueError: eps: expected a real number (int, float, numpy scalar or 0-d tensor) for view 'third', got str '0.01'
    """
    if isinstance(eps, Mapping):
        missing = [v for v in target_views if v not in eps]
        if missing:
            raise ValueError(f"eps: no budget for target view(s) {missing}; got keys {sorted(eps)}")
        out = {v: eps[v] for v in target_views}
    else:
        out = {v: eps for v in target_views}
    resolved: dict[str, float] = {}
    for v, given in out.items():
        e = _real_scalar(given)
        if isinstance(e, bool) or not isinstance(e, (int, float, np.integer, np.floating)):
            raise ValueError(
                f"eps: expected a real number (int, float, numpy scalar or 0-d tensor) for view {v!r}, got "
                + _describe(given)
            )
        if not is_real(e, 0, numpy=True):
            shown = e if type(e) in (int, float) else float(e)
            raise ValueError(f"eps: expected a finite number >= 0 for view {v!r}, got {shown!r}")
        resolved[v] = float(e)
    return resolved


def _check_norm(norm: str) -> None:
    if norm not in NORMS:
        raise ValueError(f"norm: expected one of {list(NORMS)}, got {norm!r}")


def _per_sample_norm(t: Tensor) -> Tensor:
    """l2 norm over all but the first dim, shaped (B, 1, 1, 1) for broadcasting."""
    return t.flatten(1).norm(p=2, dim=1).view(-1, *([1] * (t.ndim - 1)))


def project(delta: Tensor, eps: float, norm: Norm = "linf") -> Tensor:
    """Project a perturbation (B, ...) onto the ``eps``-ball, per sample for ``l2``.

    Args:
        delta: perturbation, first dim is the batch.
        eps: radius (pixel units).
        norm: ``"linf"`` clamps each entry to ``[-eps, eps]``; ``"l2"`` rescales each sample whose norm exceeds
            ``eps`` to norm ``eps``.

    Example:
        >>> import torch
        >>> project(torch.tensor([[3.0, -4.0]]), 1.0, "l2")
        tensor([[ 0.6000, -0.8000]])
        >>> project(torch.tensor([[3.0, -0.5]]), 1.0, "linf")
        tensor([[ 1.0000, -0.5000]])
    """
    _check_norm(norm)
    if norm == "linf":
        return delta.clamp(-eps, eps)
    n = _per_sample_norm(delta)
    return delta * torch.clamp(eps / (n + _TINY), max=1.0)


def _draw(shape: torch.Size, like: Tensor, generator: torch.Generator | None, kind: str) -> Tensor:
    """Standard normal or ``U(0, 1)`` draws with ``like``'s dtype/device, made on ``generator``'s device."""
    device = like.device if generator is None else generator.device
    fn = torch.rand if kind == "uniform" else torch.randn
    out = fn(shape, generator=generator, device=device, dtype=like.dtype)
    return out.to(like.device, non_blocking=True) if out.device != like.device else out


def _random_point(x: Tensor, eps: float, norm: Norm, generator: torch.Generator | None) -> Tensor:
    """``clip(x + delta0, 0, 1)`` for a random ``delta0`` in the ball (see :func:`random_start`)."""
    if norm == "linf":
        if generator is None or generator.device == x.device:
            delta = torch.empty_like(x).uniform_(-eps, eps, generator=generator)
        else:
            delta = torch.empty(x.shape, dtype=x.dtype, device=generator.device).uniform_(
                -eps, eps, generator=generator
            )
            delta = delta.to(x.device, non_blocking=True)
    else:
        d = _draw(x.shape, x, generator, "normal")
        r = _draw(torch.Size([x.shape[0]]), x, generator, "uniform").view(-1, *([1] * (x.ndim - 1))) * eps
        delta = d.mul_(r / (_per_sample_norm(d) + _TINY))
    return delta.add_(x).clamp_(0.0, 1.0)


def random_start(x: Tensor, eps: float, norm: Norm = "linf", generator: torch.Generator | None = None) -> Tensor:
    """A random initial perturbation inside the ``eps``-ball with ``x + delta`` in ``[0, 1]``.

    ``linf``: ``delta ~ U(-eps, eps)`` per pixel (Wong et al. 2020). ``l2``: per sample, a uniformly random
    direction (a normalised Gaussian) scaled to a radius ``r ~ U(0, eps)``; note that this puts more mass near
    the centre than a uniform draw from the ball's volume would (which concentrates at ``r ~ eps`` in
    high dimension). In both cases ``x + delta`` is then clamped to ``[0, 1]``. :func:`pgd` uses exactly these
    draws (same generator calls), so ``x + random_start(x, ...)`` is its starting point.

    Args:
        x: clean images (B, 3, H, W) in ``[0, 1]``.
        eps: radius.
        norm: ``"linf"`` or ``"l2"``.
        generator: source of randomness (any device; draws are moved to ``x.device``).
    """
    _check_norm(norm)
    with torch.no_grad():
        return _random_point(x.detach(), eps, norm, generator) - x.detach()


def _check_loss(loss: object) -> Tensor:
    if not isinstance(loss, Tensor) or loss.numel() != 1:
        shape = tuple(loss.shape) if isinstance(loss, Tensor) else type(loss).__name__
        raise ValueError(f"loss_fn: expected a scalar Tensor, got {shape}")
    if not loss.requires_grad:
        raise RuntimeError(
            "loss_fn: the returned loss does not require grad, so it cannot be differentiated w.r.t. the views "
            "(is the forward wrapped in torch.no_grad / inference_mode, or does it detach the images?)"
        )
    return loss.reshape(())


@register_attack("pgd")
def pgd(
    loss_fn: LossFn,
    views: Mapping[str, Tensor],
    eps: float | Mapping[str, float],
    steps: int,
    *,
    alpha: float | Mapping[str, float] | None = None,
    norm: Norm = "linf",
    target_views: str | Sequence[str] = VIEW_NAMES,
    generator: torch.Generator | None = None,
    random_init: bool = True,
    loss_scale: float = 1.0,
) -> dict[str, Tensor]:
    """Projected gradient ascent on ``loss_fn`` in pixel space, jointly over ``target_views``.

    Each step computes ``g = d loss / d delta`` (``torch.autograd.grad`` w.r.t. the perturbations only) and
    updates ``delta += alpha * sign(g)`` (``linf``) or ``delta += alpha * g / ||g||_2`` per sample and view
    (``l2``), projects onto the ``eps``-ball of the view, then clamps ``x + delta`` to ``[0, 1]``. Non-finite
    gradient entries are treated as 0. A view whose budget is 0 is left untouched.

    Args:
        loss_fn: maps a views dict (all views, perturbed ones substituted) to a scalar loss to maximise.
        views: clean views ``{name: (B, 3, H, W)}`` in ``[0, 1]``; not modified.
        eps: radius in pixel units, a float for all target views or a per-view mapping.
        steps: number of gradient steps (>= 1).
        alpha: step size (float or per-view mapping); ``None`` means ``eps`` for one step and ``2.5 * eps /
            steps`` otherwise (Madry et al. 2018).
        norm: ``"linf"`` or ``"l2"``.
        target_views: ``"both" | "third" | "wrist"`` or a sequence of view names to perturb.
        generator: randomness of the random start (``None``: the global RNG).
        random_init: start from :func:`random_start` (True) or from ``delta = 0``.
        loss_scale: the loss is multiplied by this before differentiation. Directions are scale-invariant; use
            a large value (e.g. the GradScaler's scale) under float16 autocast to avoid gradient underflow.

    Returns:
        New dict with every key of ``views``: perturbed target views (new tensors in ``[0, 1]``) and the other
        views as given (detached, same storage). Everything is detached.

    Raises:
        ValueError: invalid ``eps``/``alpha``/``steps``/``norm``/``target_views``, or a non-scalar loss.
        RuntimeError: the loss does not depend differentiably on the views.

    Example:
        >>> import torch
        >>> views = {"third": torch.rand(2, 3, 8, 8), "wrist": torch.rand(2, 3, 8, 8)}
        >>> adv = pgd(lambda v: (v["third"] ** 2).sum(), views, 4 / 255, steps=3, target_views="third")
        >>> bool((adv["third"] - views["third"]).abs().max() <= 4 / 255 + 1e-6)
        True
        >>> torch.equal(adv["wrist"], views["wrist"])  # not attacked: passed through
        True
    """
    _check_norm(norm)
    if not is_int(steps, 1):
        raise ValueError(f"steps: expected an int >= 1, got {steps!r}")
    if not is_real(loss_scale, 0, lo_open=True):
        raise ValueError(f"loss_scale: expected a finite number > 0, got {loss_scale!r}")
    targets = resolve_target_views(target_views, available=tuple(views))
    eps_v = resolve_eps(eps, targets)
    if alpha is None:
        alpha_v = {v: e if steps == 1 else 2.5 * e / steps for v, e in eps_v.items()}
    else:
        try:
            alpha_v = resolve_eps(alpha, targets)
        except ValueError as err:
            raise ValueError(str(err).replace("eps:", "alpha:", 1)) from None

    clean = {k: v.detach() for k, v in views.items()}
    active = [v for v in targets if eps_v[v] > 0.0]
    if not active:
        return dict(clean)
    # Work in image space: adv = clip(x + delta). Under l_inf the projection onto the ball and the clamp to
    # [0, 1] are then one clamp to the precomputed per-pixel bounds [max(x - eps, 0), min(x + eps, 1)].
    with torch.no_grad():
        bounds = {}
        if norm == "linf":
            bounds = {v: ((clean[v] - eps_v[v]).clamp_(min=0.0), (clean[v] + eps_v[v]).clamp_(max=1.0)) for v in active}
        adv = {
            v: _random_point(clean[v], eps_v[v], norm, generator) if random_init else clean[v].clone() for v in active
        }
    for _ in range(steps):
        leaves = {v: a.requires_grad_(True) for v, a in adv.items()}  # d loss / d adv == d loss / d delta
        with torch.enable_grad():  # also when called under no_grad (e.g. from an evaluation loop)
            inputs = dict(clean)
            inputs.update(leaves)
            loss = _check_loss(loss_fn(inputs))
            if loss_scale != 1.0:
                loss = loss * loss_scale
            grads = torch.autograd.grad(loss, [leaves[v] for v in active], allow_unused=True)
        del inputs, loss
        if all(g is None for g in grads):
            raise RuntimeError(
                f"loss_fn: the loss does not depend on any attacked view {active} (it must be differentiable "
                "w.r.t. the views it is given; does it detach or replace them?)"
            )
        with torch.no_grad():
            new = {}
            for v, g in zip(active, grads, strict=True):
                a = leaves[v].detach()
                if g is None:  # the loss ignores this view: nothing to ascend
                    new[v] = a
                    continue
                g = torch.nan_to_num(g, nan=0.0)  # a fresh tensor (autograd may return expanded views)
                if norm == "linf":
                    new[v] = torch.clamp(torch.add(a, g.sign_(), alpha=alpha_v[v]), *bounds[v])
                else:
                    d = (a - clean[v]) + g * (alpha_v[v] / (_per_sample_norm(g) + _TINY))
                    new[v] = project(d, eps_v[v], "l2").add_(clean[v]).clamp_(0.0, 1.0)
            adv = new
    out = dict(clean)
    out.update(adv)
    return out


def fgsm_rs(
    loss_fn: LossFn,
    views: Mapping[str, Tensor],
    eps: float | Mapping[str, float],
    *,
    alpha: float | Mapping[str, float] | None = None,
    norm: Norm = "linf",
    target_views: str | Sequence[str] = VIEW_NAMES,
    generator: torch.Generator | None = None,
    loss_scale: float = 1.0,
) -> dict[str, Tensor]:
    """FGSM with a random start (Fast-AT, Wong et al. 2020): :func:`pgd` with one step from a random start.

    ``delta0 ~ U(-eps, eps)`` (``linf``; see :func:`random_start` for ``l2``), one step of size ``alpha``
    (default ``eps``, the paper's setting) along ``sign(grad)`` or the per-sample normalised gradient,
    projection onto the ``eps``-ball, clamp to ``[0, 1]``. With ``alpha >= 2 * eps`` under ``linf`` the result
    is ``clip(x + eps * sign(grad))`` wherever the gradient is non-zero, whatever the random start.

    Args:
        loss_fn: maps a views dict to a scalar loss.
        views: clean views in ``[0, 1]``.
        eps: radius (float or per-view mapping), pixel units.
        alpha: step size; ``None`` = ``eps``.
        norm: ``"linf"`` or ``"l2"``.
        target_views: ``"both" | "third" | "wrist"`` or view names.
        generator: randomness of the start.
        loss_scale: see :func:`pgd`.

    Returns:
        Perturbed views (detached); untouched views are returned as given.

    Example:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> views = {"third": torch.rand(2, 3, 8, 8), "wrist": torch.rand(2, 3, 8, 8)}
        >>> adv = fgsm_rs(lambda v: v["third"].sum() - v["wrist"].sum(), views, 2 / 255, norm="l2", generator=g)
        >>> bool(((adv["wrist"] - views["wrist"]).flatten(1).norm(dim=1) <= 2 / 255 + 1e-6).all())
        True
    """
    return pgd(
        loss_fn,
        views,
        eps,
        1,
        alpha=alpha,
        norm=norm,
        target_views=target_views,
        generator=generator,
        random_init=True,
        loss_scale=loss_scale,
    )


@torch.no_grad()
def perturbation_norms(clean: Tensor, adv: Tensor) -> tuple[Tensor, Tensor]:
    """``(max |adv - clean|, mean over samples of ||adv - clean||_2)`` as 0-dim tensors (no host sync).

    Example:
        >>> import torch
        >>> linf, l2 = perturbation_norms(torch.zeros(2, 3, 2, 2), torch.full((2, 3, 2, 2), 0.5))
        >>> float(linf), round(float(l2), 4)
        (0.5, 1.7321)
    """
    d = (adv - clean).float()
    return d.abs().amax(), d.flatten(1).norm(p=2, dim=1).mean()

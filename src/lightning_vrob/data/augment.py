"""Training-time image augmentation: the per-view random shift of DrQ / robomimic.

:func:`random_shift` pads a batch of images by ``pad`` pixels (edge pixels repeated) and crops a window of the
original size at a random offset, independently per image. :class:`~lightning_vrob.data.MultiViewDataModule`
applies it to each view of training batches (``random_shift=...``) with its own seeded generator, so the
augmentation is the same in every run of a seed whatever else draws from the global RNG.

Hand-written (a pad and one gather) rather than ``torchvision.transforms.RandomCrop``: torchvision is not a
dependency (its CPU wheels do not follow torch's releases), and its transforms draw from the global RNG, which a
Fast-AT run consumes differently from an SFT run.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from lightning_vrob._checks import is_int


def check_shift(pad: object, name: str = "random_shift") -> int:
    """``pad`` as an int >= 0.

    Raises:
        ValueError: not an int (bools refused) or negative; the message names ``name`` and the value.
    """
    if not is_int(pad, 0):
        raise ValueError(f"{name}: expected an int >= 0 (pixels of padding), got {pad!r}")
    return pad


def draw_shifts(batch_size: int, pad: int, generator: torch.Generator | None = None) -> Tensor:
    """Offsets ``(B, 2)`` long (row, column) in ``[0, 2 * pad]``, drawn on the CPU from ``generator``."""
    return torch.randint(0, 2 * pad + 1, (batch_size, 2), generator=generator)


def random_shift(images: Tensor, pad: int, generator: torch.Generator | None = None) -> Tensor:
    """Pad ``(B, C, H, W)`` images by ``pad`` pixels (replicate) and crop each back to ``(H, W)`` at a random offset.

    The offsets come from ``generator`` (a CPU generator; None: the global RNG) whatever the images' device, so a
    seeded generator gives the same shifts on CPU and GPU. Values are only moved, never mixed: the output range is
    the input's.

    Args:
        images: ``(B, C, H, W)`` floating-point images.
        pad: maximum shift in pixels (0: the images are returned unchanged).
        generator: source of the offsets.

    Returns:
        the shifted images, same shape, dtype and device.

    Raises:
        ValueError: ``pad`` not an int >= 0, or images not 4-D.
    """
    check_shift(pad, "pad")
    if images.ndim != 4:
        raise ValueError(f"images: expected (B, C, H, W), got shape {tuple(images.shape)}")
    if pad == 0:
        return images
    b, _, h, w = images.shape
    shifts = draw_shifts(b, pad, generator).to(images.device)
    padded = F.pad(images, (pad, pad, pad, pad), mode="replicate").permute(0, 2, 3, 1)  # (B, H+2p, W+2p, C)
    rows = torch.arange(h, device=images.device)[None, :] + shifts[:, :1]  # (B, H)
    cols = torch.arange(w, device=images.device)[None, :] + shifts[:, 1:]  # (B, W)
    idx = torch.arange(b, device=images.device)[:, None, None]
    return padded[idx, rows[:, :, None], cols[:, None, :]].permute(0, 3, 1, 2).contiguous()

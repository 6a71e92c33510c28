"""Stateless step schedules and seeds shared by the training-perturbation callbacks.

Which optimiser steps a callback is active on, and the seed of each micro-batch's random draws, are pure
functions of integers (a seed, the optimiser step, the global rank, a micro-batch counter). That gives
three properties at no cost:

- **resumption**: a run resumed from a checkpoint makes the same decisions and draws as an uninterrupted
  one, as long as the callbacks restore their micro-batch counter (they do, in ``state_dict``);
- **DDP**: the on/off decision of a step depends only on ``trainer.global_step``, so all ranks attack (or
  swap) on the same steps and none waits for another, while the random draws include the global rank, so
  the random starts differ across ranks;
- **composition**: callbacks sharing a ``schedule_seed`` see the same uniform number ``u(step)`` and each is
  active on the steps where ``u`` falls in its own window ``[offset, offset + prob)``. Non-overlapping
  windows make them mutually exclusive per step. The paper's SFT->AT+Swap recipe is
  ``FastATCallback(prob=0.75)`` (window ``[0, 0.75)``) plus ``ViewSwapCallback(prob=0.25,
  schedule_offset=0.75)`` (window ``[0.75, 1)``) with the same ``schedule_seed``.
"""

from __future__ import annotations

from lightning_vrob._checks import is_int, is_real

_MASK64 = (1 << 64) - 1


def splitmix64(x: int) -> int:
    """One round of the SplitMix64 mixer (Steele et al. 2014) on a 64-bit integer.

    Example:
        >>> splitmix64(0) != splitmix64(1)
        True
    """
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x ^ (x >> 31)


def mix_seed(*keys: int) -> int:
    """Hash a sequence of integers into a 63-bit seed (usable by ``torch.Generator.manual_seed``).

    The hash is deterministic across processes and Python versions (no use of ``hash()``).

    Example:
        >>> mix_seed(0, 1, 2) == mix_seed(0, 1, 2), mix_seed(0, 1, 2) == mix_seed(0, 2, 1)
        (True, False)
    """
    h = 0x6A09E667F3BCC908
    for k in keys:
        h = splitmix64(h ^ (int(k) & _MASK64))
    return h >> 1


def unit_uniform(*keys: int) -> float:
    """A deterministic number in ``[0, 1)`` from integer keys (53 bits of :func:`mix_seed`)."""
    return (mix_seed(*keys) >> 10) / float(1 << 53)


class StepSchedule:
    """The optimiser steps on which a callback is active.

    Step ``t`` is active when ``unit_uniform(seed, t)`` falls in ``[offset, offset + prob)``. Two schedules
    with the same ``seed`` and disjoint windows are never active on the same step; over many steps each is
    active on a ``prob`` fraction of them.

    Args:
        prob: fraction of steps that are active, in ``[0, 1]``.
        offset: start of the window in ``[0, 1 - prob]``.
        seed: the schedule seed; share it between callbacks that must be exclusive.

    Raises:
        ValueError: if ``prob`` or ``offset`` is out of range (the message names the argument and value).

    Example:
        >>> at, swap = StepSchedule(0.75, seed=3), StepSchedule(0.25, offset=0.75, seed=3)
        >>> any(at.active(t) and swap.active(t) for t in range(1000))
        False
        >>> sum(at.active(t) or swap.active(t) for t in range(1000))
        1000
    """

    def __init__(self, prob: float, offset: float = 0.0, seed: int = 0) -> None:
        validate_prob("prob", prob)
        validate_prob("schedule_offset", offset)
        if offset + prob > 1.0 + 1e-12:
            raise ValueError(
                f"schedule_offset: the window [schedule_offset, schedule_offset + prob) must lie in [0, 1], got "
                f"schedule_offset={offset} with prob={prob}"
            )
        validate_int("schedule_seed", seed)
        self.prob = float(prob)
        self.offset = float(offset)
        self.seed = int(seed)

    @property
    def window(self) -> tuple[float, float]:
        """The window ``[offset, offset + prob)`` of the per-step uniform number."""
        return self.offset, self.offset + self.prob

    def active(self, step: int) -> bool:
        """Whether optimiser step ``step`` is active."""
        if self.prob >= 1.0:
            return True
        if self.prob <= 0.0:
            return False
        u = unit_uniform(self.seed, 0x5C4ED, step)
        return self.offset <= u < self.offset + self.prob

    def raised(self, increment: float, max_prob: float = 1.0) -> StepSchedule:
        """This schedule with ``prob`` raised by ``increment`` (capped at ``max_prob``), same seed.

        The window keeps its start when it still fits in ``[0, 1)`` and otherwise ends at 1 (it grows downwards).

        Example:
            >>> StepSchedule(0.25, offset=0.75).raised(0.25)
            StepSchedule(prob=0.5, offset=0.5, seed=0)
            >>> StepSchedule(0.25).raised(0.5, max_prob=0.5)
            StepSchedule(prob=0.5, offset=0.0, seed=0)
        """
        new_prob = min(self.prob + increment, max_prob)
        offset = self.offset if self.offset + new_prob <= 1.0 else 1.0 - new_prob
        return StepSchedule(new_prob, offset, self.seed)

    def yielding_to(self, other: StepSchedule) -> StepSchedule:
        """This schedule without the steps ``other`` is active on, so the two are exclusive again.

        Schedules with different seeds draw independent numbers and cannot be made exclusive by their windows:
        ``self`` is returned unchanged. Otherwise the part of this window outside ``other``'s window is kept (the
        larger side if ``other`` splits it in two).

        Example:
            >>> StepSchedule(0.75).yielding_to(StepSchedule(0.5, offset=0.5))
            StepSchedule(prob=0.5, offset=0.0, seed=0)
            >>> StepSchedule(0.5, offset=0.5).yielding_to(StepSchedule(0.75))
            StepSchedule(prob=0.25, offset=0.75, seed=0)
        """
        if other.seed != self.seed:
            return self
        lo, hi = other.window
        below = max(0.0, min(self.offset + self.prob, lo) - self.offset)
        above_start = max(self.offset, hi)
        above = max(0.0, self.offset + self.prob - above_start)
        prob, offset = (below, self.offset) if below >= above else (above, above_start)
        return StepSchedule(prob, min(offset, 1.0 - prob), self.seed)

    def overlaps(self, other: StepSchedule) -> bool:
        """Whether the two schedules can be active on the same step (always, for different seeds)."""
        if other.seed != self.seed:
            return self.prob > 0 and other.prob > 0
        (a, b), (c, d) = self.window, other.window
        return max(a, c) < min(b, d)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, StepSchedule):
            return NotImplemented
        return (self.prob, self.offset, self.seed) == (other.prob, other.offset, other.seed)

    def __hash__(self) -> int:
        return hash((self.prob, self.offset, self.seed))

    def __repr__(self) -> str:
        return f"StepSchedule(prob={self.prob}, offset={self.offset}, seed={self.seed})"


def validate_prob(name: str, value: object) -> float:
    """Check that ``value`` is a real number in ``[0, 1]``; raise ``ValueError`` naming ``name`` otherwise."""
    if not is_real(value, 0, 1):
        raise ValueError(f"{name}: expected a number in [0, 1], got {value!r}")
    return float(value)


def validate_int(name: str, value: object, *, minimum: int | None = None) -> int:
    """Check that ``value`` is an int (not a bool), optionally ``>= minimum``; raise ``ValueError`` otherwise."""
    if not is_int(value, minimum):
        expected = "an int" if minimum is None else f"an int >= {minimum}"
        raise ValueError(f"{name}: expected {expected}, got {value!r}")
    return int(value)

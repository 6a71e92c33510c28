"""What the library's callbacks share: the protocol check, the views accessor, RNG forking and mode handling.

One home for the checks and context managers that :class:`~lightning_vrob.callbacks.fast_at.FastATCallback`,
:class:`~lightning_vrob.callbacks.view_swap.ViewSwapCallback`,
:class:`~lightning_vrob.callbacks.view_reliance.ViewRelianceProbe` and
:class:`~lightning_vrob.callbacks.closed_loop_eval.ClosedLoopEvalCallback` need, so they report the same
problem with the same exception type:

- :func:`check_protocol` raises ``MisconfigurationException`` (Lightning's exception for a trainer/module set-up
  that cannot work) when the LightningModule lacks a method of the policy protocol;
- :func:`check_strategy` rejects sharded strategies for callbacks that call the unwrapped module;
- :func:`views_of` reads ``batch["views"]`` of a contract batch, with the same error for every callback;
- :func:`fork_rng_for` forks the global RNG of the CPU and the views' device around extra forwards;
- :func:`module_mode` runs a block in train or eval mode and leaves no trace (flags, BatchNorm statistics);
- :func:`seeded_generator` gives a generator seeded from integer keys, cached per device;
- :func:`validate_name` and :func:`warn_if_metrics_collide` keep several instances' metrics apart;
- :func:`float32_block` runs a block in true float32 (autocast and TF32 off);
- :class:`NamedCallback` is the base of the callbacks several instances of may share a Trainer (``name``,
  ``metrics_prefix``, a ``state_key`` from the arguments), and
  :class:`ScheduledCallback` adds the step schedule and micro-batch counter of the callbacks that edit
  training batches.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, MutableMapping, Sequence
from contextlib import contextmanager
from typing import Any, ClassVar, Literal

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import rank_zero_warn
from lightning.pytorch.utilities.exceptions import MisconfigurationException
from torch import Tensor
from torch.nn.modules.batchnorm import _BatchNorm
from typing_extensions import override

from lightning_vrob.attacks import VIEW_SETS, resolve_target_views
from lightning_vrob.callbacks._schedule import StepSchedule, mix_seed, validate_int

PROTOCOL: dict[str, str] = {
    "action_loss": "action_loss(batch) -> Tensor` (a scalar loss that is differentiable w.r.t. batch['views'])",
    "predict_action_chunk": "predict_action_chunk(views, instruction, proprio=None) -> Tensor` (B, T, A)",
}
"""The policy protocol's methods (any LightningModule that has them works with the callbacks), with the signature
and contract the error message names."""

_SHARDED = ("FSDPStrategy", "DeepSpeedStrategy", "ModelParallelStrategy", "XLAFSDPStrategy")


def check_protocol(pl_module: Any, who: str, *methods: str) -> None:
    """Raise ``MisconfigurationException`` unless ``pl_module`` has each of ``methods`` (default: ``action_loss``).

    Args:
        pl_module: the LightningModule (any object: the check is on its attributes).
        who: the caller, named in the message (e.g. ``"FastATCallback"``).
        *methods: names from :data:`PROTOCOL`.

    Raises:
        MisconfigurationException: a method is missing or not callable; the message names the caller, the
            method with its signature, and the module's class.
        ValueError: a name is not a protocol method.

    Example:
        >>> try:
        ...     check_protocol(object(), "MyCallback", "predict_action_chunk")
        ... except MisconfigurationException as err:
        ...     print(err)
        MyCallback needs the LightningModule to implement `predict_action_chunk(...) -> Tensor` ...; object has no ...
    """
    for name in methods or ("action_loss",):
        if name not in PROTOCOL:
            raise ValueError(f"methods: expected names from {sorted(PROTOCOL)}, got {name!r}")
        if not callable(getattr(pl_module, name, None)):
            short = PROTOCOL[name].split(" -> ")[0]
            raise MisconfigurationException(
                f"{who} needs the LightningModule to implement `{PROTOCOL[name]}; {type(pl_module).__name__} has no "
                f"{short} method"
            )


def check_strategy(trainer: L.Trainer, who: str) -> None:
    """Reject strategies whose model must be called through the wrapper (sharded parameters).

    Raises:
        MisconfigurationException: under FSDP, DeepSpeed, model-parallel or XLA-FSDP strategies.
    """
    names = {c.__name__ for c in type(trainer.strategy).__mro__}
    if names.intersection(_SHARDED):
        raise MisconfigurationException(
            f"{who} runs its extra forward on the unwrapped LightningModule, which is not valid under "
            f"{type(trainer.strategy).__name__} (sharded parameters); use a DDP or single-device strategy"
        )


def views_of(batch: Any, who: str, needed: Sequence[str]) -> dict[str, Tensor]:
    """The views dict of a contract batch (a shallow copy), with a clear error if the batch breaks the contract.

    Raises:
        MisconfigurationException: the batch is not a dict with ``batch["views"]`` a mapping, or lacks a view of
            ``needed``.
    """
    if not isinstance(batch, MutableMapping) or not isinstance(batch.get("views"), Mapping):
        raise MisconfigurationException(
            f"{who} expects dict batches with batch['views'] = {{'third': (B,3,H,W), 'wrist': (B,3,H,W)}}; got "
            f"{type(batch).__name__}" + (f" with keys {sorted(batch)}" if isinstance(batch, Mapping) else "")
        )
    views = batch["views"]
    missing = [v for v in needed if v not in views]
    if missing:
        raise MisconfigurationException(f"{who}: batch['views'] has no view(s) {missing}; got {sorted(views)}")
    return dict(views)


@contextmanager
def fork_rng_for(device: torch.device) -> Iterator[None]:
    """Fork the global RNG of the CPU and of ``device`` (if it is a CUDA device) for the duration."""
    if device.type == "cuda":
        idx = device.index if device.index is not None else torch.cuda.current_device()
        ctx = torch.random.fork_rng(devices=[idx], device_type="cuda")
    else:
        ctx = torch.random.fork_rng(devices=[])
    with ctx:
        yield


ModuleMode = Literal["current", "train", "eval"]


@contextmanager
def module_mode(module: torch.nn.Module, mode: ModuleMode) -> Iterator[None]:
    """Run a block in ``mode`` and leave no trace on ``module``.

    ``"current"`` keeps every submodule's flag, ``"train"`` calls ``module.train()`` (the module's own
    definition of training mode, e.g. frozen BatchNorm layers that stay in eval), ``"eval"`` calls
    ``module.eval()``. Afterwards every submodule's ``training`` flag is as before, and the running statistics
    of BatchNorm layers that were in training mode during the block are restored (a forward in training mode
    updates them).
    """
    if mode not in ("current", "train", "eval"):
        raise ValueError(f"mode: expected 'current', 'train' or 'eval', got {mode!r}")
    # walking the modules costs ~1 us each: skip the flags when they cannot change
    flags = [(m, m.training) for m in module.modules()] if mode != "current" else []
    try:
        if mode == "eval":
            module.eval()
        elif mode == "train":
            module.train()
        bn_state = [
            (m, [t.clone() for t in (m.running_mean, m.running_var, m.num_batches_tracked) if t is not None])
            for m in module.modules()
            if isinstance(m, _BatchNorm) and m.training and m.track_running_stats
        ]
        try:
            yield
        finally:
            with torch.no_grad():
                for m, saved in bn_state:
                    live = [t for t in (m.running_mean, m.running_var, m.num_batches_tracked) if t is not None]
                    for dst, src in zip(live, saved, strict=True):
                        dst.copy_(src)
    finally:
        for m, flag in flags:
            m.training = flag


def seeded_generator(cache: dict[torch.device, torch.Generator], device: torch.device, *keys: int) -> torch.Generator:
    """A ``torch.Generator`` on ``device`` seeded with ``mix_seed(*keys)``; one generator per device is kept in
    ``cache`` and re-seeded (creating a CUDA generator costs more than seeding it)."""
    gen = cache.get(device)
    if gen is None:
        gen = cache[device] = torch.Generator(device=device)
    gen.manual_seed(mix_seed(*keys))
    return gen


def resolve_view_choice(views: object) -> tuple[str, ...]:
    """The view names of a callback's ``views`` argument: ``"both"``, ``"third"`` or ``"wrist"``.

    Raises:
        ValueError: any other value (the message names ``views`` and the value).

    Example:
        >>> resolve_view_choice("wrist")
        ('wrist',)
    """
    if not isinstance(views, str) or views not in VIEW_SETS:
        raise ValueError(f"views: expected one of {list(VIEW_SETS)}, got {views!r}")
    return resolve_target_views(views)


def loss_of(outputs: Any) -> Tensor | None:
    """The loss tensor of a ``training_step`` output (a Tensor or a dict with ``"loss"``), else None."""
    if isinstance(outputs, Tensor):
        return outputs
    if isinstance(outputs, Mapping) and isinstance(outputs.get("loss"), Tensor):
        return outputs["loss"]
    return None


def should_log(trainer: Any) -> bool:
    """Whether the trainer will write this training step's logged metrics to its loggers.

    True on the steps selected by ``Trainer(log_every_n_steps=...)`` (and under ``fast_dev_run``). The callbacks
    compute and log their metrics only then: ``self.log`` costs ~0.1-1 ms per call on a CPU, which is
    measurable against a small model's step, and values logged on other steps would never reach a logger.
    """
    if getattr(trainer, "fast_dev_run", False):
        return True
    connector = getattr(trainer, "_logger_connector", None)
    try:
        return bool(connector.should_update_logs)  # type: ignore[union-attr]
    except Exception:  # noqa: BLE001 - a private Lightning attribute; log rather than fail if it changes
        return True


def validate_name(name: object) -> str | None:
    """Check a callback's optional ``name`` (a part of its metric names); raise ``ValueError`` naming it otherwise.

    Example:
        >>> validate_name("third"), validate_name(None)
        ('third', None)
    """
    if name is None:
        return None
    if not isinstance(name, str) or not name or name.strip("/ ") != name:
        raise ValueError(f"name: expected None or a non-empty string without leading/trailing '/', got {name!r}")
    return name


def warn_if_metrics_collide(trainer: Any, callback: Any) -> None:
    """Warn (once, from the first of them) when several of the trainer's callbacks log under
    ``callback.metrics_prefix``: Lightning would keep the last value logged in a step, or average an epoch's."""
    same = [
        cb for cb in getattr(trainer, "callbacks", []) if getattr(cb, "metrics_prefix", None) == callback.metrics_prefix
    ]
    if len(same) > 1 and same[0] is callback:
        rank_zero_warn(
            f"{type(callback).__name__}: {len(same)} callbacks log their metrics as '{callback.metrics_prefix}/...', "
            "so their values overwrite or average each other; give each instance its own name=..."
        )


@contextmanager
def float32_block(device: torch.device) -> Iterator[None]:
    """Autocast off and, on CUDA, TF32 off (10-bit mantissas), so matmuls and convolutions run in true float32.

    Uses the ``allow_tf32`` flags, which every supported torch version has (torch >= 2.9 maps them onto its
    ``fp32_precision`` settings); both are restored afterwards.
    """
    with torch.autocast(device_type=device.type, enabled=False):
        if device.type != "cuda":
            yield
            return
        matmul, cudnn = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
        try:
            yield
        finally:
            torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = matmul, cudnn


class NamedCallback(Callback):
    """Base of the callbacks that several instances of may share a Trainer, told apart by an optional ``name``.

    Subclasses set :attr:`metrics_root` (e.g. ``"train/at"``), pass their ``name`` argument to this constructor
    (checked by :func:`validate_name`) and return the arguments that tell their instances apart from
    :meth:`_state_key_arguments` (the :attr:`state_key` is built from them).

    Raises:
        ValueError: ``name`` is not None or a non-empty string without leading/trailing ``/``.
    """

    metrics_root: ClassVar[str] = ""
    """The prefix of an unnamed instance's metrics."""

    def __init__(self, name: str | None = None) -> None:
        super().__init__()
        self._name = validate_name(name)

    @property
    def metrics_prefix(self) -> str:
        """``<metrics_root>`` or ``<metrics_root>/<name>``: this instance logs its metrics as ``<metrics_prefix>/...``."""
        return self.metrics_root if self._name is None else f"{self.metrics_root}/{self._name}"

    @property
    @override
    def state_key(self) -> str:
        """The class name with :meth:`_state_key_arguments`, then ``name`` when one was given."""
        named = {} if self._name is None else {"name": self._name}
        return self._generate_state_key(**self._state_key_arguments(), **named)

    def _state_key_arguments(self) -> dict[str, Any]:
        """The constructor's arguments that tell two instances apart, in a fixed order (part of checkpoints' keys)."""
        return {}


class ScheduledCallback(NamedCallback):
    """A :class:`NamedCallback` active on the optimiser steps of a :class:`StepSchedule`, with seeded per-micro-batch
    draws: the schedule (as the constructor gave it and as it is now), the ``seed`` and the micro-batch counter,
    and their part of ``state_dict``/``load_state_dict``."""

    _batches_seen: int = 0

    def _set_schedule(self, prob: float, schedule_offset: float, schedule_seed: int, seed: int) -> None:
        """Validate and set ``seed`` and the step schedule (the constructor's window is kept for ``state_key``)."""
        self.seed = self._init_seed = validate_int("seed", seed)
        self.schedule = StepSchedule(prob, schedule_offset, schedule_seed)
        self._init_schedule = self.schedule  # the constructor's window: part of state_key, unlike a changed one
        self._batches_seen = 0

    @property
    def prob(self) -> float:
        """Fraction of optimiser steps the callback is active on."""
        return self.schedule.prob

    def is_active(self, step: int) -> bool:
        """Whether optimiser step ``step`` is active (the same answer on every rank)."""
        return self.schedule.active(step)

    def _schedule_state(self) -> dict[str, Any]:
        """The ``state_dict`` entries of the counter, the seed and the current window."""
        return {
            "batches_seen": self._batches_seen,
            "seed": self.seed,
            "schedule": [self.schedule.prob, self.schedule.offset],
        }

    def _load_schedule_state(self, state_dict: Mapping[str, Any]) -> None:
        """Restore :meth:`_schedule_state` (with defaults, so checkpoints without an entry load)."""
        self._batches_seen = int(state_dict.get("batches_seen", 0))
        self.seed = int(state_dict.get("seed", self.seed))
        # a window changed during the run (CollapseAlarm(action="swap")) is restored with it
        prob, offset = state_dict.get("schedule", (self.schedule.prob, self.schedule.offset))
        self.schedule = StepSchedule(float(prob), float(offset), self.schedule.seed)


__all__ = [
    "PROTOCOL",
    "MisconfigurationException",
    "NamedCallback",
    "ScheduledCallback",
    "check_protocol",
    "check_strategy",
    "float32_block",
    "fork_rng_for",
    "loss_of",
    "module_mode",
    "resolve_view_choice",
    "seeded_generator",
    "should_log",
    "validate_name",
    "views_of",
    "warn_if_metrics_collide",
]

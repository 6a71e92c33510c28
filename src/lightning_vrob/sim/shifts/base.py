"""The base of every environment shift: :class:`Shift`, its registry, validation and model-edit helpers.

A :class:`Shift` perturbs one episode along one axis, at one of five severity levels, deterministically given
its seed. The env adapter calls three hooks:

- :meth:`Shift.after_reset` after every ``reset()`` + ``set_init_state()`` (LIBERO's default ``hard_reset=True``
  rebuilds the MuJoCo model at reset, so every model edit is re-applied each episode). Edits to the model are
  undone first when the same model is reused (``hard_reset=False``), so they never accumulate;
- :meth:`Shift.transform_obs` on each raw observation dict, after the adapter flipped the images upright;
- :meth:`Shift.transform_instruction` on the task instruction.

After :meth:`Shift.after_reset` the observation returned by ``set_init_state`` is stale; get a fresh one with
:func:`refresh_observation`.

Model edits go through :func:`model_set`, which makes sure the model has a pristine snapshot
(:class:`lightning_vrob.sim._mujoco.ModelSnapshot`, the same one the env adapter restores between episodes) before
the first edit; :func:`restore_model` writes it back.

A new axis is one module with its severity table and a :class:`Shift` subclass decorated with
:func:`register_shift` (its ``name`` must be one of :data:`lightning_vrob.conditions.SHIFT_AXES`), imported by the
package ``__init__``.
"""

from __future__ import annotations

import abc
import zlib
from typing import Any, ClassVar, TypeVar

import numpy as np

from lightning_vrob._checks import is_int
from lightning_vrob._registry import NameRegistry
from lightning_vrob.conditions import SHIFT_AXES
from lightning_vrob.sim._mujoco import model_snapshot, restore_snapshot

__all__ = [
    "SEVERITY_LEVELS",
    "THIRD_IMAGE_KEY",
    "WRIST_IMAGE_KEY",
    "Shift",
    "make_shift",
    "refresh_observation",
    "register_shift",
    "registered_shifts",
    "restore_model",
]

SEVERITY_LEVELS: tuple[int, ...] = (1, 2, 3, 4, 5)
THIRD_IMAGE_KEY = "agentview_image"
WRIST_IMAGE_KEY = "robot0_eye_in_hand_image"

# Severity tables (one per axis module). Geometric and intensity parameters (camera, robot, light diffuse /
# specular / tilt / ambient, layout xy / yaw) are drawn with magnitude uniform in [0.5, 1] x the level's maximum
# and a random sign (:func:`signed`), so a level always means a perturbation of about that size (never a
# near-zero draw); colours are drawn uniformly.


# ----------------------------------------------------------------------------------------------------------------
# Validation and small helpers (shared by the axis modules of this package)
# ----------------------------------------------------------------------------------------------------------------


def check_severity(severity: int | None) -> int | None:
    if severity is None:
        return None
    if not is_int(severity, numpy=True) or int(severity) not in SEVERITY_LEVELS:
        raise ValueError(f"`severity` must be None or one of {list(SEVERITY_LEVELS)}, got {severity!r}")
    return int(severity)


def check_level(level: int, arg: str) -> int:
    """A severity level that must be given (1..5)."""
    if not is_int(level, numpy=True) or int(level) not in SEVERITY_LEVELS:
        raise ValueError(f"`{arg}` must be one of {list(SEVERITY_LEVELS)}, got {level!r}")
    return int(level)


def check_seed(seed: int) -> int:
    if not is_int(seed, 0, numpy=True):
        raise ValueError(f"`seed` must be a non-negative int, got {seed!r}")
    return int(seed)


def signed(rng: np.random.Generator, max_abs: float) -> float:
    """A value of magnitude uniform in ``[0.5, 1] * max_abs`` with a random sign."""
    return float(rng.choice((-1.0, 1.0)) * rng.uniform(0.5, 1.0) * max_abs)


def stable_hash(text: str) -> int:
    """A hash of ``text`` that is the same in every process (unlike ``hash``)."""
    return zlib.crc32(text.encode("utf-8")) & 0xFFFFFFFF


def unwrap(env: Any) -> Any:
    """The robosuite env inside a LIBERO ``OffScreenRenderEnv`` or a :class:`~lightning_vrob.sim.envs.SimEnv`."""
    cur = env
    for _ in range(8):
        if hasattr(cur, "sim") and hasattr(cur, "robots") and not hasattr(cur, "regenerate_obs_from_state"):
            return cur
        nxt = getattr(cur, "env", None)
        if nxt is None:
            break
        cur = nxt
    if hasattr(cur, "sim") and hasattr(cur, "robots"):
        return cur
    raise TypeError(f"`env` must be a LIBERO/robosuite env (with .sim and .robots), got {type(env).__name__}")


def mujoco() -> Any:
    """The ``mujoco`` module (a clear error naming the ``sim`` extra when it is missing)."""
    from lightning_vrob._optional import require

    return require("mujoco", "sim", "environment shifts")


def refresh_observation(env: Any) -> dict[str, Any]:
    """Recompute and return the observation dict after the sim or the model was edited (no physics step).

    Args:
        env: a LIBERO env (``OffScreenRenderEnv``) or its robosuite env.

    Returns:
        The raw observation dict (images still upside down, as LIBERO renders them).
    """
    inner = unwrap(env)
    inner.sim.forward()
    inner._update_observables(force=True)
    return inner._get_observations()


def model_set(model: Any, field_name: str, index: Any, value: Any) -> None:
    """Write ``model.<field_name>[index] = value`` after making sure the model has a pristine snapshot."""
    model_snapshot(model)
    getattr(model, field_name)[index] = value


def restore_model(env: Any) -> int:
    """Undo every model edit made since the model's pristine snapshot (cameras, lights, materials).

    :meth:`Shift.after_reset` calls it first, so edits never carry over between episodes on a reused model
    (``hard_reset=False``); call it yourself before a clean episode on a raw LIBERO env with ``hard_reset=False``.
    :class:`lightning_vrob.sim.envs.SimEnv` restores the same snapshot between episodes.

    Args:
        env: a LIBERO env, :class:`~lightning_vrob.sim.envs.SimEnv` or robosuite env.

    Returns:
        The number of model arrays restored.
    """
    inner = unwrap(env)
    restored = restore_snapshot(inner.sim.model)
    if restored:
        inner.sim.forward()
    return max(restored, 0)


# ----------------------------------------------------------------------------------------------------------------
# The Shift base class
# ----------------------------------------------------------------------------------------------------------------


class Shift(abc.ABC):
    """One perturbation axis at one severity, deterministic given ``seed``.

    The parameters of an episode are drawn in :meth:`after_reset` from a generator seeded by ``(seed, axis stream,
    a draw from the adapter's rng)`` (or ``(seed, axis stream, episode index)`` when no rng is passed): the same
    seed and rng state give the same episode (episodes stay paired across conditions and severities), a different
    seed gives a different one even for the same rng, and different axes draw independent numbers
    (:attr:`stream`).

    Args:
        severity: level in ``1..5``, or ``None`` to draw a level uniformly per episode (the LIBERO-Plus mix).
        seed: non-negative int.

    Raises:
        ValueError: if ``severity`` or ``seed`` is invalid.
    """

    name: ClassVar[str] = ""

    def __init__(self, severity: int | None = None, seed: int = 0) -> None:
        self.severity = check_severity(severity)
        self.seed = check_seed(seed)
        self._episode = 0
        self._level: int | None = self.severity
        self._params: dict[str, Any] = {}

    @property
    def level(self) -> int | None:
        """The severity level used by the current episode (drawn per episode when ``severity`` is None)."""
        return self._level

    def _stream_params(self) -> tuple[Any, ...]:
        """The parameters that say *what* the axis perturbs (a camera name, a material list); mixed into the entropy."""
        return ()

    @property
    def stream(self) -> int:
        """This axis's random stream: a stable hash of its name and :meth:`_stream_params`.

        Mixed into every episode's entropy so that two axes never draw the same numbers for the same seed and
        episode (the camera's azimuth and the robot's joint offsets used to be one draw). Severity and seed are not
        part of it: the same episode at another severity draws the same numbers (a paired, scaled perturbation).
        """
        return stable_hash(repr((self.name, *self._stream_params())))

    def _episode_rng(self, rng: np.random.Generator | None) -> np.random.Generator:
        if rng is None:
            entropy = [self.seed, self.stream, self._episode]
        elif isinstance(rng, np.random.Generator):
            entropy = [self.seed, self.stream, int(rng.integers(0, 2**63 - 1))]
        else:
            raise TypeError(f"`rng` must be a numpy.random.Generator or None, got {type(rng).__name__}")
        self._episode += 1
        erng = np.random.default_rng(entropy)
        self._level = self.severity if self.severity is not None else int(erng.integers(1, 6))
        return erng

    def after_reset(self, env: Any, rng: np.random.Generator | None = None) -> None:
        """Apply the episode's perturbation to the env; call after every reset + ``set_init_state``.

        Model edits left by any earlier shift on the same model are undone first (:func:`restore_model`), so one
        shift applies per episode.

        Args:
            env: the LIBERO env (``OffScreenRenderEnv``) or its robosuite env.
            rng: the adapter's generator for this episode (one integer is drawn from it), or None.
        """
        erng = self._episode_rng(rng)
        self._params = {}
        if env is not None:
            restore_model(env)
        self._apply(env, erng)

    @abc.abstractmethod
    def _apply(self, env: Any, rng: np.random.Generator) -> None:
        """Axis-specific edit of the env for one episode, with the episode's generator; sets ``self._params``."""

    def transform_obs(self, obs: dict[str, Any]) -> dict[str, Any]:
        """Return the observation the policy sees (default: unchanged)."""
        return obs

    def transform_instruction(self, text: str) -> str:
        """Return the instruction the policy sees (default: unchanged)."""
        return text

    def undo(self, env: Any) -> None:
        """Undo the model edits (see :func:`restore_model`); state edits (robot, layout) end at the next reset."""
        restore_model(env)

    def describe(self) -> dict[str, Any]:
        """The parameters actually applied in the current episode, JSON-serialisable (for the JSONL log)."""
        return {
            "condition": self.name,
            "severity": self.severity,
            "level": self._level,
            "seed": self.seed,
            "episode": self._episode,
            **self._params,
        }

    def __repr__(self) -> str:
        return f"{type(self).__name__}(severity={self.severity}, seed={self.seed})"


def reset_controller(robot: Any) -> None:
    """Make the arm controller hold the current joint configuration (goal pose and nullspace posture)."""
    ctrl = robot.controller
    q = np.array(robot.sim.data.qpos[robot._ref_joint_pos_indexes])
    if hasattr(ctrl, "update_initial_joints"):
        ctrl.update_initial_joints(q)
    ctrl.update(force=True)
    if hasattr(ctrl, "reset_goal"):
        ctrl.reset_goal()
    gripper_ctrl = getattr(robot, "gripper_controller", None)
    if gripper_ctrl is not None and hasattr(gripper_ctrl, "reset_goal"):
        gripper_ctrl.reset_goal()


_T = TypeVar("_T", bound=type)
_SHIFTS: NameRegistry[type[Shift]] = NameRegistry("register_shift", "a Shift subclass")


def register_shift(cls: _T) -> _T:
    """Class decorator: make :func:`make_shift` build ``cls`` for the condition ``cls.name``.

    Registering the same class again is a no-op.

    Raises:
        ValueError: ``cls.name`` is not one of :data:`lightning_vrob.conditions.SHIFT_AXES` (add new axes there
            first), or another class already registered it.
        TypeError: ``cls`` is not a :class:`Shift` subclass.
    """
    if not (isinstance(cls, type) and issubclass(cls, Shift)):
        raise TypeError(f"register_shift: expected a Shift subclass, got {cls!r}")
    if cls.name not in SHIFT_AXES:
        raise ValueError(f"register_shift: {cls.__name__}.name must be one of {list(SHIFT_AXES)}, got {cls.name!r}")
    _SHIFTS.register(cls.name, cls)
    return cls


def registered_shifts() -> dict[str, type[Shift]]:
    """Axis name -> shift class, in :data:`~lightning_vrob.conditions.SHIFT_AXES` order (a copy)."""
    reg = _SHIFTS.copy()
    return {axis: reg[axis] for axis in SHIFT_AXES if axis in reg}


def make_shift(condition: str, severity: int | None = None, seed: int = 0) -> Shift:
    """Build the shift for one evaluation condition.

    Args:
        condition: one of :data:`lightning_vrob.conditions.SHIFT_AXES`.
        severity: level in ``1..5``, or None to draw a level per episode.
        seed: non-negative int; with the adapter's rng it fixes every parameter of every episode.

    Returns:
        The :class:`Shift`.

    Raises:
        ValueError: if ``condition`` (no shift is registered under it), ``severity`` or ``seed`` is invalid.

    Example:
        >>> make_shift("camera", severity=3, seed=1)
        CameraShift(severity=3, seed=1)
    """
    return _SHIFTS.get(condition, "condition")(severity=severity, seed=seed)

"""Which instruction an evaluated LIBERO task hands the policy, and the check that training data used the same.

LIBERO has two instructions per task, and the two conventions are both in use:

- ``"bddl"``: the BDDL file's ``:language`` field, lower-case ("pick the akita black bowl between the plate and the
  ramekin and place it on the plate"), what LIBERO's env reports and what this library's generated demos record;
- ``"task_language"``: LIBERO's ``task.language``, derived from the BDDL file name ("pick up the black bowl between
  the plate and the ramekin and place it on the plate"), what openvla-oft's, openpi's and LeRobot's LIBERO
  evaluations hand the policy and what the LeRobot and RLDS LIBERO datasets carry.

A policy trained on one and evaluated on the other meets instructions it never saw. :func:`resolve_instruction_source`
picks the convention the training data follows (``"auto"``), and :func:`check_instructions` raises (or warns) when
an evaluated task's instruction is not among the training instructions, naming the nearest one.

LIBERO-Plus variants: a language variant's instruction is its own BDDL ``:language`` (the paraphrase) under both
conventions, as upstream's benchmark gives it. For the other variants upstream's ``task.language`` is the file name
with the perturbation parameters in it ("... on the plate view 0 0 100 2 352 initstate 0"), a leak LIBERO-Plus's
issue #65 measured at +8 points of success for pi0.5; :func:`libero_task_language` strips them, so a variant's
instruction is its unperturbed task's.
"""

from __future__ import annotations

import difflib
import re
import warnings
from collections.abc import Collection, Iterable, Mapping
from typing import Any

__all__ = [
    "INSTRUCTION_SOURCES",
    "check_instructions",
    "check_instruction_source",
    "libero_task_language",
    "resolve_instruction_source",
    "task_instruction",
]

INSTRUCTION_SOURCES: tuple[str, ...] = ("bddl", "task_language")
"""The two conventions; options also accept ``"auto"`` (follow the training data)."""

_PLUS_PARAMS = re.compile(
    r"(?:_view_-?\d+_-?\d+_-?\d+_-?\d+_-?\d+_initstate_\d+(?:_noise_\d+)?"
    r"|_language_\d+|_light_\d+|_(?:table|tb)_\d+|_add_\d+|(?:_moved)?_level\d+_sample\d+)"
)


def libero_task_language(task_name: str) -> str:
    """LIBERO's ``task.language`` of a task, from its name (the BDDL file stem), by LIBERO's own rule.

    Scene tasks of LIBERO-90/10 (``"KITCHEN_SCENE3_turn_on_the_stove"``) drop the scene prefix; LIBERO-Plus's
    perturbation parameters are dropped too (see the module docstring).

    Example:
        >>> libero_task_language("LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket")
        'put both the alphabet soup and the tomato sauce in the basket'
        >>> libero_task_language("pick_up_the_milk_and_place_it_in_the_basket_view_0_0_100_0_0_initstate_3")
        'pick up the milk and place it in the basket'
    """
    if not isinstance(task_name, str) or not task_name:
        raise ValueError(f"task_name: expected a task name (BDDL file stem), got {task_name!r}")
    name = _PLUS_PARAMS.sub("", task_name.removesuffix(".bddl"))
    if name[0].isupper():  # LIBERO-100 scene tasks: "<ROOM>_SCENE<k>_<instruction>"
        m = re.search(r"SCENE\d+_", name)
        if m:
            name = name[m.end() :]
    return " ".join(name.split("_"))


def check_instruction_source(value: Any, name: str = "instruction_source", *, auto: bool = True) -> str:
    """``value`` validated as one of :data:`INSTRUCTION_SOURCES` (or ``"auto"`` when ``auto``)."""
    allowed = (*INSTRUCTION_SOURCES, "auto") if auto else INSTRUCTION_SOURCES
    if value not in allowed:
        raise ValueError(f"{name}: expected one of {list(allowed)}, got {value!r}")
    return str(value)


def task_instruction(task_name: str, bddl_language: str, source: str) -> str:
    """A LIBERO task's instruction under ``source`` (``"bddl"`` or ``"task_language"``).

    Args:
        task_name: the task's name (BDDL file stem), e.g. :attr:`TaskInfo.name <lightning_vrob.sim.tasks.TaskInfo>`.
        bddl_language: its BDDL ``:language``.
        source: the convention; a LIBERO-Plus language variant always gives its BDDL ``:language``.
    """
    check_instruction_source(source, "source", auto=False)
    if source == "bddl" or "_language_" in task_name:
        return bddl_language.strip().lower()
    return libero_task_language(task_name)


def resolve_instruction_source(
    source: str, train_instructions: Collection[str] | None, tasks: Iterable[tuple[str, str]]
) -> str:
    """The convention to evaluate with: ``source`` itself, or for ``"auto"`` the one the training data follows.

    Args:
        source: ``"auto"``, ``"bddl"`` or ``"task_language"``.
        train_instructions: the training data's instructions (None: unknown, ``"auto"`` gives ``"bddl"``, the
            convention of this library's generated demos).
        tasks: ``(task_name, bddl_language)`` of the evaluated tasks.

    Returns:
        ``"bddl"`` or ``"task_language"``: for ``"auto"``, the one under which more evaluated tasks' instructions
        occur in the training data (``"bddl"`` on a tie).
    """
    check_instruction_source(source, "instruction_source")
    if source != "auto":
        return source
    if not train_instructions:
        return "bddl"
    train = {_norm(t) for t in train_instructions}
    tasks = list(tasks)
    hits = {s: sum(_norm(task_instruction(n, lang, s)) in train for n, lang in tasks) for s in INSTRUCTION_SOURCES}
    return "task_language" if hits["task_language"] > hits["bddl"] else "bddl"


def _norm(text: str) -> str:
    return " ".join(str(text).strip().lower().rstrip(".").split())


def check_instructions(
    evaluated: Mapping[Any, str],
    train_instructions: Collection[str],
    on_mismatch: str = "raise",
    *,
    what: str = "evaluation",
    flag: str = "instruction_check",
) -> list[Any]:
    """Check that every evaluated task's instruction occurs in the training data (case and spacing ignored).

    Args:
        evaluated: task key (e.g. ``(suite, task_id)``) -> the instruction it is evaluated with, before any
            language shift.
        train_instructions: the training data's instructions.
        on_mismatch: ``"raise"`` or ``"warn"``.
        what: who checks, for the message.
        flag: the option that turns the error into a warning, for the message.

    Returns:
        The keys whose instruction is not in the training data (empty when all are).

    Raises:
        ValueError: with ``on_mismatch="raise"``, when an instruction is missing; the message names the task, its
            instruction and the nearest training instruction.
    """
    if on_mismatch not in ("raise", "warn"):
        raise ValueError(f"{flag}: expected 'raise' or 'warn', got {on_mismatch!r}")
    train = sorted({_norm(t) for t in train_instructions})
    if not train:
        return []
    missing = [k for k, text in evaluated.items() if _norm(text) not in set(train)]
    if not missing:
        return []
    lines = []
    for k in missing[:5]:
        near = difflib.get_close_matches(_norm(evaluated[k]), train, n=1, cutoff=0.0)
        lines.append(f"{k}: {evaluated[k]!r} (nearest training instruction: {near[0] if near else None!r})")
    more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
    msg = (
        f"{what}: {len(missing)} evaluated task(s) have an instruction the training data never had: "
        + "; ".join(lines)
        + more
        + ". The training data may follow the other LIBERO convention (instruction_source 'bddl' vs "
        f"'task_language'); set {flag}='warn' to evaluate anyway"
    )
    if on_mismatch == "raise":
        raise ValueError(msg)
    warnings.warn(msg, UserWarning, stacklevel=2)
    return missing

"""The one JSON-lines reader and the one JSON coercion of the package (numpy and stdlib only).

:func:`read_jsonl` reads a JSONL file (the rollout runner's results, the closed-loop callback's ``episodes.jsonl``
and progress logs, the data generator's ``attempts.jsonl``, the report's rollout files) into its JSON objects and
says which lines it skipped and why: a line that does not parse is a ``"torn last line"`` when it is the last
non-blank line and the file does not end with a newline (a writer killed mid-line, or still writing), else
``"invalid JSON"``; a line that parses to something other than an object is ``"not a JSON object"``. Blank lines
are ignored. A missing file reads as empty. Bytes that are not UTF-8 are read as U+FFFD (so a line torn inside a
multi-byte character is skipped, not an error).

:func:`to_json_value` turns a value into plain JSON data with one set of rules (see there); every file the package
writes as JSON goes through it. :func:`write_text_atomic` is the one atomic file write of the package's records
(a temporary file beside the target, fsync, rename): a reader never sees a half-written file.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path, PurePath
from typing import Any

import numpy as np

__all__ = ["INVALID", "NOT_OBJECT", "TORN", "JsonlRead", "read_jsonl", "write_text_atomic", "to_json_value"]

TORN = "torn last line"
"""The reason for an unparsable last line of a file that does not end with a newline."""
INVALID = "invalid JSON"
"""The reason for any other line that does not parse."""
NOT_OBJECT = "not a JSON object"
"""The reason for a line that parses to a list, a number, a string, ``true``/``false`` or ``null``."""


@dataclasses.dataclass(frozen=True)
class JsonlRead:
    """What :func:`read_jsonl` read.

    Attributes:
        rows: the JSON objects, in file order.
        line_numbers: the 1-based line number of each row (parallel to :attr:`rows`).
        skipped: ``(line number, reason)`` of every non-blank line not in :attr:`rows`, reason one of
            :data:`TORN`, :data:`INVALID`, :data:`NOT_OBJECT`.
    """

    rows: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    line_numbers: list[int] = dataclasses.field(default_factory=list)
    skipped: list[tuple[int, str]] = dataclasses.field(default_factory=list)


def read_jsonl(path: str | os.PathLike[str]) -> JsonlRead:
    """The JSON objects of a JSONL file, with their line numbers, and the lines skipped with their reasons.

    Args:
        path: the file; a missing file reads as empty.

    Returns:
        The :class:`JsonlRead`.

    Raises:
        OSError: the file exists but cannot be read (e.g. a directory).

    Example:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "log.jsonl"
        >>> _ = p.write_text('{"a": 1}\\n[2]\\n{oops\\n{"a": 3}\\n{"a"')
        >>> r = read_jsonl(p)
        >>> r.rows, r.line_numbers, r.skipped
        ([{'a': 1}, {'a': 3}], [1, 4], [(2, 'not a JSON object'), (3, 'invalid JSON'), (5, 'torn last line')])
    """
    try:
        text = Path(path).read_bytes().decode("utf-8", errors="replace")
    except FileNotFoundError:
        return JsonlRead()
    lines = text.split("\n")
    last = max((i for i, line in enumerate(lines) if line.strip()), default=-1)
    out = JsonlRead()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            out.skipped.append((i + 1, TORN if i == last and not text.endswith("\n") else INVALID))
            continue
        if isinstance(obj, dict):
            out.rows.append(obj)
            out.line_numbers.append(i + 1)
        else:
            out.skipped.append((i + 1, NOT_OBJECT))
    return out


def to_json_value(x: Any, *, ndigits: int | None = None) -> Any:
    """``x`` as plain JSON data (``json.dumps`` writes it without a ``default=`` and with ``allow_nan=False``).

    The rules: ``None``, ``bool``, ``str`` and ``int`` stay (subclasses such as ``np.str_`` or an ``IntEnum``
    become the plain type); a finite ``float`` stays (rounded to ``ndigits`` decimals when given), a non-finite
    one becomes ``None`` (JSON has no NaN); numpy scalars become the Python value (``np.bool_`` a ``bool``);
    a mapping becomes a ``dict`` with ``str`` keys; lists, tuples and numpy arrays become lists; sets sorted lists;
    a path its ``str``; containers are converted recursively.

    Args:
        x: the value.
        ndigits: round every float to this many decimals (None: floats as they are).

    Returns:
        The JSON data.

    Raises:
        TypeError: ``x`` holds anything else (the message names where and the type).

    Example:
        >>> to_json_value({"a": (np.float32(0.5), float("nan")), 2: {np.int64(3), 1}, "p": Path("x")})
        {'a': [0.5, None], '2': [1, 3], 'p': 'x'}
    """
    return _convert(x, ndigits, "value")


def _convert(x: Any, ndigits: int | None, where: str) -> Any:
    if x is None or type(x) in (bool, str, int):
        return x
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, str):
        return str.__str__(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        f = float(x)
        if not math.isfinite(f):
            return None
        return f if ndigits is None else round(f, ndigits)
    if isinstance(x, Mapping):
        return {str(k): _convert(v, ndigits, f"{where}[{k!r}]") for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_convert(v, ndigits, f"{where}[{i}]") for i, v in enumerate(x)]
    if isinstance(x, np.ndarray):
        return _convert(x.tolist(), ndigits, where)
    if isinstance(x, (set, frozenset)):
        items = [_convert(v, ndigits, f"{where}[...]") for v in x]
        try:
            return sorted(items)
        except TypeError:  # mixed types: a stable order all the same
            return sorted(items, key=lambda v: json.dumps(v, sort_keys=True))
    if isinstance(x, PurePath):
        return str(x)
    t = type(x)
    name = t.__qualname__ if t.__module__ == "builtins" else f"{t.__module__}.{t.__qualname__}"
    raise TypeError(
        f"{where}: expected JSON data (None, bool, int, float, str, a mapping, list, tuple, set, path, numpy scalar "
        f"or array), got {name}"
    )


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` through ``path.tmp`` and a rename, so a crash leaves the old file or the new one."""
    path = os.fspath(path)
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)

"""The one JSONL reader and the one JSON coercion (``lightning_vrob._jsonio``)."""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from pathlib import Path, PurePosixPath

import numpy as np
import pytest

from lightning_vrob._jsonio import INVALID, NOT_OBJECT, TORN, JsonlRead, read_jsonl, to_json_value


# ---------------------------------------------------------------------------------------------------- reader
def test_rows_keep_their_line_numbers_and_blank_lines_are_ignored(tmp_path: Path) -> None:
    path = tmp_path / "a.jsonl"
    path.write_text('{"a": 1}\n\n   \n{"a": 2}\r\n', encoding="utf-8")
    read = read_jsonl(path)
    assert read.rows == [{"a": 1}, {"a": 2}] and read.line_numbers == [1, 4] and read.skipped == []


def test_a_torn_last_line_is_told_from_an_invalid_one(tmp_path: Path) -> None:
    path = tmp_path / "a.jsonl"
    path.write_text('{"a": 1}\n{not json\n{"a": 2}\n{"a": 3', encoding="utf-8")
    read = read_jsonl(path)
    assert read.rows == [{"a": 1}, {"a": 2}] and read.line_numbers == [1, 3]
    assert read.skipped == [(2, INVALID), (4, TORN)] and TORN == "torn last line" and INVALID == "invalid JSON"


def test_an_unparsable_last_line_that_ends_with_a_newline_is_invalid_not_torn(tmp_path: Path) -> None:
    path = tmp_path / "a.jsonl"
    path.write_text('{"a": 1}\n{"a": 2\n\n', encoding="utf-8")
    assert read_jsonl(path).skipped == [(2, INVALID)]


def test_lines_that_are_not_objects_are_skipped_with_their_reason(tmp_path: Path) -> None:
    path = tmp_path / "a.jsonl"
    path.write_text('[1, 2]\n3\n"s"\nnull\n{"a": 1}\n', encoding="utf-8")
    read = read_jsonl(path)
    assert read.rows == [{"a": 1}] and read.line_numbers == [5]
    assert read.skipped == [(1, NOT_OBJECT), (2, NOT_OBJECT), (3, NOT_OBJECT), (4, NOT_OBJECT)]


def test_a_line_torn_inside_a_multibyte_character_is_skipped_not_an_error(tmp_path: Path) -> None:
    path = tmp_path / "a.jsonl"
    path.write_bytes(b'{"a": "\xc3\xa9"}\n{"a": "\xc3')
    read = read_jsonl(path)
    assert read.rows == [{"a": "é"}] and read.skipped == [(2, TORN)]


def test_a_missing_file_reads_as_empty_and_a_directory_is_an_error(tmp_path: Path) -> None:
    assert read_jsonl(tmp_path / "missing.jsonl") == JsonlRead()
    assert read_jsonl(str(tmp_path / "missing.jsonl")).rows == []
    with pytest.raises(OSError):
        read_jsonl(tmp_path)


def test_an_empty_file_reads_as_empty(tmp_path: Path) -> None:
    path = tmp_path / "a.jsonl"
    path.write_text("", encoding="utf-8")
    assert read_jsonl(path) == JsonlRead()


# ------------------------------------------------------------------------------------------------ coercion
class _Colour(enum.IntEnum):
    RED = 1


@dataclasses.dataclass
class _Point:
    x: int
    y: int


def test_plain_json_values_stay_as_they_are() -> None:
    for x in (None, True, False, 0, -3, 1.5, "s", [], {}):
        assert to_json_value(x) == x and type(to_json_value(x)) is type(x)


def test_non_finite_floats_become_none() -> None:
    assert to_json_value([math.nan, math.inf, -math.inf, np.float32("nan"), np.float64("inf")]) == [None] * 5
    assert json.dumps(to_json_value({"x": math.nan}), allow_nan=False) == '{"x": null}'


def test_numpy_scalars_become_python_numbers_and_bools() -> None:
    got = to_json_value([np.int64(3), np.uint8(255), np.float32(0.5), np.float64(0.25), np.bool_(True), np.str_("s")])
    assert got == [3, 255, 0.5, 0.25, True, "s"]
    assert [type(v) for v in got] == [int, int, float, float, bool, str]
    assert type(to_json_value(_Colour.RED)) is int


def test_arrays_tuples_and_sets_become_lists() -> None:
    assert to_json_value(np.arange(4, dtype=np.int32).reshape(2, 2)) == [[0, 1], [2, 3]]
    assert to_json_value(np.array([1.0, np.nan])) == [1.0, None]
    assert to_json_value(np.array(2.5)) == 2.5
    assert to_json_value((1, (2, 3))) == [1, [2, 3]]
    assert to_json_value({3, 1, 2}) == [1, 2, 3] and to_json_value(frozenset({"b", "a"})) == ["a", "b"]
    assert to_json_value({1, "a"}) == to_json_value({"a", 1})  # mixed types: still one order


def test_mappings_get_str_keys_and_paths_become_str() -> None:
    got = to_json_value({1: "a", np.int64(2): Path("/x/y"), "p": PurePosixPath("a/b")})
    assert got == {"1": "a", "2": "/x/y", "p": "a/b"}


def test_nested_containers_are_converted_all_the_way_down() -> None:
    x = {"a": [{"b": (np.float32(1.5), {"c": np.array([np.nan, 2.0])})}], "s": {np.int8(1)}}
    got = to_json_value(x)
    assert got == {"a": [{"b": [1.5, {"c": [None, 2.0]}]}], "s": [1]}
    assert json.loads(json.dumps(got, allow_nan=False)) == got


def test_ndigits_rounds_every_float_and_no_int() -> None:
    got = to_json_value({"f": np.float32(0.1), "a": np.array([1 / 3]), "i": 123456789, "b": True}, ndigits=6)
    assert got == {"f": 0.1, "a": [0.333333], "i": 123456789, "b": True}
    assert to_json_value(np.float32(0.1)) == float(np.float32(0.1)) != 0.1  # without ndigits: as it is


def test_anything_else_is_a_type_error_naming_where_and_the_type() -> None:
    with pytest.raises(TypeError, match=r"value: expected JSON data .*, got object"):
        to_json_value(object())
    with pytest.raises(TypeError, match=r"value\['a'\]\[1\]: expected JSON data .*, got complex"):
        to_json_value({"a": [1, 2j]})
    with pytest.raises(TypeError, match=r"value\[0\]: expected JSON data .*, got bytes"):
        to_json_value((b"x",))
    with pytest.raises(TypeError, match=r"value: expected JSON data .*, got .*_Point"):
        to_json_value(_Point(1, 2))  # a dataclass is not JSON data: its owner says which fields to write

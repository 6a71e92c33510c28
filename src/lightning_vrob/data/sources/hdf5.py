"""LIBERO / robomimic-layout HDF5 demo files (``data/demo_i/obs/<view>``, ``data/demo_i/actions``).

The instruction comes from the ``data`` group's ``problem_info`` attribute (LIBERO), its BDDL text, or the file
name; files written by :mod:`lightning_vrob.data.generate` also say where each demo started (``init_state_index``)
and which benchmark task it is (the ``lightning_vrob_generator`` attribute).
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lightning_vrob._checks import is_int
from lightning_vrob.data.sources.base import (
    DataFormatError,
    EpisodeInfo,
    EpisodeSource,
    MissingKeyError,
    check_view_keys,
)

LIBERO_VIEW_KEYS: dict[str, str] = {"third": "agentview_rgb", "wrist": "eye_in_hand_rgb"}
"""Default HDF5 observation keys (LIBERO) for the two views."""

LIBERO_PROPRIO_KEYS: tuple[str, ...] = ("ee_states", "gripper_states")
"""Default HDF5 proprio keys (LIBERO): ee pos (3) + ee axis-angle (3) + gripper qpos (2) = 8 dims."""

HDF5_SUFFIXES = (".hdf5", ".h5", ".he5")

_SCENE_RE = re.compile(r"^[A-Z0-9_]*?SCENE\d+_")


def decode_attr(value: Any) -> str:
    """An HDF5 attribute (bytes, 0-d array, str, ...) as text."""
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray) and value.shape == ():
        return decode_attr(value.item())
    return str(value)


def instruction_from_filename(name: str) -> str:
    """Derive an instruction from a LIBERO file name, following LIBERO's ``grab_language_from_filename``.

    ``KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5`` -> ``"turn on the stove"`` (the upper-case scene prefix of
    LIBERO-90/10 names is dropped, the ``_demo`` suffix and extension removed, underscores become spaces).
    """
    stem = Path(name).name
    for suffix in (*HDF5_SUFFIXES, ".bddl"):
        if stem.endswith(suffix):
            stem = stem[: -len(suffix)]
    if stem.endswith("_demo"):
        stem = stem[: -len("_demo")]
    if stem[:1].isupper():
        stem = _SCENE_RE.sub("", stem, count=1)
    return " ".join(p for p in stem.split("_") if p)


def libero_instruction(attrs: Mapping[str, Any], path: str | Path) -> str:
    """Language instruction of a LIBERO HDF5 file.

    Order: ``problem_info["language_instruction"]`` (JSON attribute of the ``data`` group), then the ``:language``
    field of the ``bddl_file_content`` attribute, then the file name (:func:`instruction_from_filename`).
    """
    if "problem_info" in attrs:
        try:
            info = json.loads(decode_attr(attrs["problem_info"]))
            lang = info.get("language_instruction") if isinstance(info, dict) else None
            if isinstance(lang, (list, tuple)):
                lang = " ".join(str(x) for x in lang)
            if lang and str(lang).strip():
                return " ".join(str(lang).split())
        except (json.JSONDecodeError, TypeError):
            pass
    if "bddl_file_content" in attrs:
        # the library's one BDDL reader (stdlib only; imported here so the data package loads without lightning_vrob.sim)
        from lightning_vrob.sim.bddl import find_bddl_language

        lang = find_bddl_language(decode_attr(attrs["bddl_file_content"]))
        if lang:
            return lang
    return instruction_from_filename(str(path))


GENERATOR_ATTR = "lightning_vrob_generator"
"""``data`` group attribute (JSON with ``suite``, ``task_id``, ...) written by :mod:`lightning_vrob.data.generate`."""


def generator_info(attrs: Mapping[str, Any], where: str) -> dict[str, Any]:
    """The generator's JSON attribute of a ``data`` group (empty when absent: LIBERO's own files).

    Raises:
        DataFormatError: the attribute is present but not a JSON object.
    """
    if GENERATOR_ATTR not in attrs:
        return {}
    raw = decode_attr(attrs[GENERATOR_ATTR])
    try:
        info = json.loads(raw)
    except json.JSONDecodeError as err:
        raise DataFormatError(f"attribute {GENERATOR_ATTR!r} of {where} is not JSON ({err}): {raw[:200]!r}") from err
    if not isinstance(info, dict):
        raise DataFormatError(f"attribute {GENERATOR_ATTR!r} of {where}: expected a JSON object, got {raw[:200]!r}")
    return info


def _optional_int(value: Any, what: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, np.ndarray) and value.size == 1:
        value = value.reshape(()).item()
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise DataFormatError(f"{what}: expected an integer, got {value!r}")
    return int(value)


def _demo_sort_key(name: str) -> tuple[int, str]:
    m = re.search(r"(\d+)$", name)
    return (int(m.group(1)) if m else -1, name)


class HDF5Source(EpisodeSource):
    """Episodes of one LIBERO/robomimic-layout HDF5 file (``data/demo_i/...``).

    Args:
        path: the ``.hdf5`` file.
        view_keys: ``{"third": obs_key, "wrist": obs_key}`` under ``data/demo_i/obs``
            (default :data:`LIBERO_VIEW_KEYS`).
        action_key: dataset under ``data/demo_i`` holding actions (N, A).
        proprio_keys: ``obs`` keys concatenated into proprio (default :data:`LIBERO_PROPRIO_KEYS`).
        use_proprio: load proprio (False: skip it, the keys need not exist).
        instruction: override the instruction of every episode (default: read from the file, see
            :func:`libero_instruction`).
        max_episodes: keep only the first N demos (in ``demo_<i>`` order; None: all). A generated task file is
            a cache that may hold more demos than a run asked for; its demos are in init-state order, so the
            first N are the ones a fresh N-demo generation would have made.

    Raises:
        ValueError: ``max_episodes`` not None or an int >= 1.
        FileNotFoundError: the file does not exist.
        MissingKeyError: a required group or key is missing (names it, the demo, the file and what exists).
        DataFormatError: image arrays that are not (N,H,W,3) uint8, or lengths that differ between images,
            actions and proprio.
    """

    kind = "hdf5"
    default_flip = True

    def __init__(
        self,
        path: str | Path,
        *,
        view_keys: Mapping[str, str] | None = None,
        action_key: str = "actions",
        proprio_keys: Sequence[str] | None = None,
        use_proprio: bool = True,
        instruction: str | None = None,
        max_episodes: int | None = None,
    ) -> None:
        super().__init__()
        import h5py

        if max_episodes is not None and not is_int(max_episodes, 1):
            raise ValueError(f"max_episodes: expected None or an int >= 1, got {max_episodes!r}")

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"HDF5 demo file not found: {str(self.path)!r}")
        self.view_keys = check_view_keys(view_keys) or dict(LIBERO_VIEW_KEYS)
        self.action_key = action_key
        self.proprio_keys = tuple(proprio_keys) if proprio_keys is not None else LIBERO_PROPRIO_KEYS
        self.use_proprio = use_proprio
        self._demos: list[str] = []
        self._file: Any = None
        where = f"file {str(self.path)!r}"
        try:
            f = h5py.File(self.path, "r")
        except OSError as err:
            raise DataFormatError(f"cannot open {where} as HDF5: {err}") from err
        with f:
            if "data" not in f:
                raise MissingKeyError(f"group 'data' not found in {where}; top-level keys: {sorted(f.keys())}")
            data = f["data"]
            self.instruction = instruction or libero_instruction(data.attrs, self.path)
            gen = generator_info(data.attrs, where)
            self.benchmark_suite: str | None = None if gen.get("suite") is None else str(gen["suite"])
            self.benchmark_task_id = _optional_int(gen.get("task_id"), f"'task_id' in {GENERATOR_ATTR!r} of {where}")
            self.render_detail = str(gen.get("mesh_detail", "full"))
            demos = sorted((k for k in data.keys() if isinstance(data[k], h5py.Group)), key=_demo_sort_key)
            if not demos:
                raise DataFormatError(f"no demo groups under 'data' in {where}; keys: {sorted(data.keys())}")
            demos = demos[:max_episodes]
            for demo in demos:
                g = data[demo]
                ctx = f"demo {demo!r} of {where}"
                if "obs" not in g:
                    raise MissingKeyError(f"group 'obs' not found in {ctx}; keys: {sorted(g.keys())}")
                obs = g["obs"]
                lengths: dict[str, int] = {}
                for view, key in self.view_keys.items():
                    if key not in obs:
                        raise MissingKeyError(
                            f"view {view!r}: key 'obs/{key}' not found in {ctx}; obs keys: {sorted(obs.keys())}"
                        )
                    ds = obs[key]
                    if ds.ndim != 4 or ds.shape[-1] != 3 or ds.dtype != np.uint8:
                        raise DataFormatError(
                            f"view {view!r}: 'obs/{key}' in {ctx} must be (N,H,W,3) uint8, "
                            f"got shape {ds.shape} dtype {ds.dtype}"
                        )
                    lengths[f"obs/{key}"] = ds.shape[0]
                    hw = (int(ds.shape[1]), int(ds.shape[2]))
                    if self.image_shapes.setdefault(view, hw) != hw:
                        raise DataFormatError(
                            f"view {view!r}: 'obs/{key}' in {ctx} has size {hw}, other demos have "
                            f"{self.image_shapes[view]}"
                        )
                if action_key not in g:
                    raise MissingKeyError(f"key {action_key!r} (actions) not found in {ctx}; keys: {sorted(g.keys())}")
                actions = np.asarray(g[action_key][()], dtype=np.float32)
                if actions.ndim != 2:
                    raise DataFormatError(f"{action_key!r} in {ctx} must be (N, A), got shape {actions.shape}")
                lengths[action_key] = actions.shape[0]
                prop = None
                if use_proprio:
                    parts = []
                    for key in self.proprio_keys:
                        if key not in obs:
                            raise MissingKeyError(
                                f"proprio key 'obs/{key}' not found in {ctx}; obs keys: {sorted(obs.keys())} "
                                "(set proprio_keys=... or use_proprio=False)"
                            )
                        arr = np.asarray(obs[key][()], dtype=np.float32)
                        arr = arr.reshape(arr.shape[0], -1)
                        lengths[f"obs/{key}"] = arr.shape[0]
                        parts.append(arr)
                    if len(set(lengths.values())) == 1:
                        prop = np.concatenate(parts, axis=1)
                if len(set(lengths.values())) != 1:
                    raise DataFormatError(f"inconsistent lengths in {ctx}: {lengths}")
                n = actions.shape[0]
                if n == 0:
                    raise DataFormatError(f"empty demo {demo!r} in {where}")
                self._demos.append(demo)
                self._actions.append(actions)
                self._proprio.append(prop)
                self.episodes.append(
                    EpisodeInfo(
                        key=demo,
                        length=int(n),
                        instruction=self.instruction,
                        task=str(self.path),
                        suite=str(self.path.parent),
                        path=str(self.path),
                        init_state=_optional_int(g.attrs.get("init_state_index"), f"'init_state_index' of {ctx}"),
                        benchmark_suite=self.benchmark_suite,
                        benchmark_task_id=self.benchmark_task_id,
                        render_detail=self.render_detail,
                    )
                )
        dims = {a.shape[1] for a in self._actions}
        if len(dims) != 1:
            raise DataFormatError(f"action dims differ between demos of {where}: {sorted(dims)}")

    def _fresh_handles(self) -> dict[str, Any]:
        return {"_file": None}

    def _h5(self) -> Any:
        self._check_pid()
        if self._file is None:
            import h5py

            self._file = h5py.File(self.path, "r")
        return self._file

    def read_frame(self, ep: int, t: int) -> dict[str, np.ndarray]:
        obs = self._h5()["data"][self._demos[ep]]["obs"]
        return {view: np.asarray(obs[key][t]) for view, key in self.view_keys.items()}

    def read_episode(self, ep: int) -> dict[str, np.ndarray]:
        obs = self._h5()["data"][self._demos[ep]]["obs"]
        return {view: np.asarray(obs[key][()]) for view, key in self.view_keys.items()}

    def close(self) -> None:
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file = None


def find_hdf5_files(directory: str | Path) -> list[Path]:
    """``*.hdf5`` (and ``.h5``) files of ``directory``, sorted; searched recursively if none at the top level."""
    d = Path(directory)
    files = sorted(p for p in d.iterdir() if p.is_file() and p.suffix in HDF5_SUFFIXES)
    if not files:
        files = sorted(p for p in d.rglob("*") if p.is_file() and p.suffix in HDF5_SUFFIXES)
    return files

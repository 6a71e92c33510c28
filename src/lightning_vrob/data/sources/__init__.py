"""Episode sources: where demonstrations come from (one owner per format, no cycle).

- :mod:`~lightning_vrob.data.sources.base`: :class:`EpisodeSource`, :class:`EpisodeInfo`, the errors.
- :mod:`~lightning_vrob.data.sources.hdf5`: LIBERO / robomimic HDF5 files (:class:`HDF5Source`).
- :mod:`~lightning_vrob.data.sources.lerobot`: LeRobot v3.0 / v2.x dataset directories (:class:`LeRobotSource`).
- :mod:`~lightning_vrob.data.sources.video`: MP4 frame decoding (:class:`VideoFrameReader`).
- :mod:`~lightning_vrob.data.sources.parquet_images`: PNG/JPEG cells of parquet files by row group.

:func:`open_sources` turns paths into sources. The format modules import only ``base`` (and ``video``); this
package imports them, and :mod:`lightning_vrob.data.dataset` imports this package.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from lightning_vrob.data.sources.base import (
    DataFormatError,
    EpisodeInfo,
    EpisodeSource,
    MissingKeyError,
    check_view_keys,
)
from lightning_vrob.data.sources.hdf5 import (
    GENERATOR_ATTR,
    HDF5_SUFFIXES,
    LIBERO_PROPRIO_KEYS,
    LIBERO_VIEW_KEYS,
    HDF5Source,
    decode_attr,
    find_hdf5_files,
    generator_info,
    instruction_from_filename,
    libero_instruction,
)
from lightning_vrob.data.sources.lerobot import (
    LEROBOT_LAYOUTS,
    LEROBOT_PROPRIO_KEYS,
    LEROBOT_VIEW_KEYS,
    LeRobotLayout,
    LeRobotSource,
    is_lerobot_dir,
    list_column_to_numpy,
    resolve_layout,
)
from lightning_vrob.data.sources.parquet_images import ParquetImageCells
from lightning_vrob.data.sources.video import VideoFrameReader

__all__ = [
    "GENERATOR_ATTR",
    "HDF5_SUFFIXES",
    "LEROBOT_LAYOUTS",
    "LEROBOT_PROPRIO_KEYS",
    "LEROBOT_VIEW_KEYS",
    "LIBERO_PROPRIO_KEYS",
    "LIBERO_VIEW_KEYS",
    "DataFormatError",
    "EpisodeInfo",
    "EpisodeSource",
    "HDF5Source",
    "LeRobotLayout",
    "LeRobotSource",
    "MissingKeyError",
    "ParquetImageCells",
    "VideoFrameReader",
    "check_view_keys",
    "decode_attr",
    "find_hdf5_files",
    "generator_info",
    "instruction_from_filename",
    "is_lerobot_dir",
    "libero_instruction",
    "list_column_to_numpy",
    "open_sources",
    "resolve_layout",
]


def open_sources(
    paths: str | Path | EpisodeSource | Sequence[str | Path | EpisodeSource],
    *,
    view_keys: Mapping[str, str] | None = None,
    action_key: str | None = None,
    proprio_keys: Sequence[str] | None = None,
    use_proprio: bool = True,
    max_episodes_per_file: int | None = None,
) -> list[EpisodeSource]:
    """Resolve paths into sources.

    Each entry may be an ``.hdf5`` file, a LeRobot dataset directory (has ``meta/info.json``), a directory of
    ``*.hdf5`` files (one source per file) or an :class:`EpisodeSource`. ``max_episodes_per_file`` keeps the first
    N demos of each HDF5 file (:class:`HDF5Source` ``max_episodes``).

    Raises:
        FileNotFoundError: a path does not exist, or a directory holds neither a LeRobot dataset nor HDF5 files.
        ValueError: ``max_episodes_per_file`` given for a LeRobot dataset or a ready-made source.
    """
    items = [paths] if isinstance(paths, (str, Path, EpisodeSource)) else list(paths)
    if not items:
        raise ValueError("paths: expected at least one file or directory, got an empty list")
    sources: list[EpisodeSource] = []
    for item in items:
        if isinstance(item, EpisodeSource):
            if max_episodes_per_file is not None:
                raise ValueError(f"max_episodes_per_file: applies to HDF5 files, not to a ready-made source {item!r}")
            sources.append(item)
            continue
        p = Path(item).expanduser()
        if not p.exists():
            raise FileNotFoundError(f"dataset path not found: {str(p)!r}")
        if p.is_dir() and is_lerobot_dir(p):
            if max_episodes_per_file is not None:
                raise ValueError(f"max_episodes_per_file: applies to HDF5 files; {str(p)!r} is a LeRobot dataset")
            kw: dict[str, Any] = {"view_keys": view_keys, "use_proprio": use_proprio}
            if action_key is not None:
                kw["action_key"] = action_key
            if proprio_keys is not None:
                kw["proprio_keys"] = proprio_keys
            sources.append(LeRobotSource(p, **kw))
            continue
        files = [p] if p.is_file() else find_hdf5_files(p)
        if not files:
            content = sorted(x.name for x in p.iterdir())[:20]
            raise FileNotFoundError(
                f"no *.hdf5 files and no LeRobot dataset (meta/info.json) in directory {str(p)!r}; it contains {content}"
            )
        for f in files:
            sources.append(
                HDF5Source(
                    f,
                    view_keys=view_keys,
                    action_key=action_key or "actions",
                    proprio_keys=proprio_keys,
                    use_proprio=use_proprio,
                    max_episodes=max_episodes_per_file,
                )
            )
    return sources

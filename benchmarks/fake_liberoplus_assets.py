"""A small, self-made stand-in for LIBERO-Plus's ``assets.zip``: what two variants of libero_spatial task 0 need.

The real scenes are in LIBERO-Plus's 6.4 GB ``assets.zip``; the folder written here holds only the files of the
light variant ``<task 0>_light_1`` and the background variant ``<task 0>_tb_2``, made from LIBERO's own tabletop
scene (``scenes/libero_tabletop_base_style.xml`` of a LIBERO assets folder):

- ``scenes/lights/tabletop_light_sync_modified_0.xml``: that scene with ``light1`` turned red (:data:`RED`) and
  moved to ``1 0 3``;
- ``scenes/tabletop_table_Bricks02_COL_VAR2_6K.xml``: that scene with its table texture replaced by a generated
  one (``textures/Bricks02_COL_VAR2_6K.png``, magenta with light stripes), and a generated blue file under the
  name of the variant's wall style (``textures/capriccio_sky.png``, a style LIBERO's own table lacks);
- the other textures the two scenes read, linked (symlinks) to LIBERO's.

Standalone (standard library and NumPy only: the PNGs are written with ``zlib``), so that the library's tests and
``benchmarks/liberoplus_upstream.py`` (run in LIBERO-Plus's own venv) write the same folder: same inputs, the same
bytes, which :func:`folder_digest` checks. ::

    python benchmarks/fake_liberoplus_assets.py OUT/assets --libero_assets <LIBERO's assets folder>

writes it and prints its digest. ``tests/test_liberoplus_assets.py`` imports this file by its path.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import struct
import xml.etree.ElementTree as ET
import zlib
from pathlib import Path

import numpy as np

BASE = "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate"  # libero_spatial task 0
LIGHT, BACKGROUND = f"{BASE}_light_1", f"{BASE}_tb_2"
LIGHT_SCENE = "scenes/lights/tabletop_light_sync_modified_0.xml"
BACKGROUND_SCENE = "scenes/tabletop_table_Bricks02_COL_VAR2_6K.xml"
SOURCE_SCENE = "scenes/libero_tabletop_base_style.xml"  # LIBERO's tabletop scene, in its assets folder
RED = [1.0, 0.2, 0.2]
LIGHT_EDIT = {"light1": {"diffuse": " ".join(map(str, RED)), "pos": "1 0 3"}}
TABLE_TEXTURE = "Bricks02_COL_VAR2_6K.png"
BACKGROUND_TEXTURES = {"tex-table": TABLE_TEXTURE}
LINKED_TEXTURES = ("light-gray-floor-tile.png", "light-gray-plaster.png", "martin_novak_wood_table.png")
GENERATED_TEXTURES = {TABLE_TEXTURE: (200, 40, 160), "capriccio_sky.png": (30, 60, 220)}


def write_scene(
    assets: Path,
    rel: str,
    edit: dict[str, dict[str, str]],
    textures: dict[str, str],
    libero_assets: str | os.PathLike[str],
) -> Path:
    """LIBERO's tabletop scene at ``assets/rel``: ``edit`` sets attributes of named elements, ``textures`` the file
    of named textures (in ``assets/textures``); every file path rewritten relative to the new location (so the
    file's bytes do not depend on where ``assets`` is)."""
    tree = ET.parse(Path(libero_assets) / SOURCE_SCENE)
    out = Path(assets) / rel
    out.parent.mkdir(parents=True, exist_ok=True)
    for node in tree.getroot().iter():
        name = node.get("name", "")
        for key, value in edit.get(name, {}).items():
            node.set(key, value)
        if node.get("file"):
            file = textures.get(name, Path(node.get("file", "")).name)
            node.set("file", os.path.relpath(Path(assets) / "textures" / file, out.parent))
    tree.write(out)
    return out


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def write_png(path: str | os.PathLike[str], img: np.ndarray) -> None:
    """An 8-bit RGB PNG of ``img`` (HxWx3 uint8), without filters (deterministic bytes)."""
    img = np.ascontiguousarray(img, dtype=np.uint8)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"img: expected HxWx3, got {img.shape}")
    h, w = img.shape[:2]
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))
    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    data = b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", header) + _png_chunk(b"IDAT", zlib.compress(raw, 9))
    Path(path).write_bytes(data + _png_chunk(b"IEND", b""))


def write_texture(path: str | os.PathLike[str], rgb: tuple[int, int, int]) -> None:
    """A 64x64 texture of colour ``rgb`` with stripes of its complement every 8 rows (a texture, not a flat colour)."""
    img = np.zeros((64, 64, 3), np.uint8)
    img[:] = rgb
    img[::8] = 255 - np.asarray(rgb, np.uint8)
    write_png(path, img)


def link_textures(assets: Path, names: list[str] | tuple[str, ...], libero_assets: str | os.PathLike[str]) -> None:
    """Symlink LIBERO's textures ``names`` into ``assets/textures``."""
    (Path(assets) / "textures").mkdir(parents=True, exist_ok=True)
    for name in names:
        (Path(assets) / "textures" / name).symlink_to(Path(libero_assets).resolve() / "textures" / name)


def make_fake_assets(assets: str | os.PathLike[str], libero_assets: str | os.PathLike[str]) -> Path:
    """Write the folder (see the module docstring) at ``assets`` (created; must not hold these files yet).

    Only what the two variants need: the textures the scene names for floor and wall are replaced by the styles'
    files, so they are not there.
    """
    root = Path(assets)
    link_textures(root, LINKED_TEXTURES, libero_assets)
    write_scene(root, LIGHT_SCENE, LIGHT_EDIT, {}, libero_assets)
    write_scene(root, BACKGROUND_SCENE, {}, BACKGROUND_TEXTURES, libero_assets)
    for name, rgb in GENERATED_TEXTURES.items():
        write_texture(root / "textures" / name, rgb)
    return root


def file_digests(root: str | os.PathLike[str]) -> dict[str, str]:
    """``{path relative to root: sha256 of its bytes}`` for every file under ``root`` (links followed)."""
    root = Path(root)
    out = {}
    for dirpath, _dirs, files in os.walk(root):
        for f in files:
            p = Path(dirpath) / f
            out[p.relative_to(root).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return dict(sorted(out.items()))


def folder_digest(root: str | os.PathLike[str]) -> str:
    """One sha256 over the relative paths and contents of every file under ``root``: equal folders, equal digests."""
    h = hashlib.sha256()
    for rel, digest in file_digests(root).items():
        h.update(f"{rel}\0{digest}\n".encode())
    return h.hexdigest()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="the folder to write (created)")
    ap.add_argument("--libero_assets", required=True, help="LIBERO's assets folder (holding scenes/, textures/)")
    args = ap.parse_args()
    root = make_fake_assets(args.out, args.libero_assets)
    print(json.dumps({"root": str(root), "digest": folder_digest(root), "files": file_digests(root)}, indent=1))


if __name__ == "__main__":
    main()

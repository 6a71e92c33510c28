"""Level of detail for visual meshes: fewer triangles in every rendered frame, the same physics.

Why: on a CPU (Mesa llvmpipe) MuJoCo's frame cost is the mesh triangles' vertex work, ~0.2-0.7 us per face and
independent of the pixel count. LIBERO scenes draw 250k-415k triangles per camera (libero_spatial task 0: two bowls
85k, the Panda's links ~150k, its mount 33k), a density no 128 px image can show.

What: :func:`reduce_visual_meshes` decimates, in a compiled ``mujoco.MjModel`` and before (or followed by) the
upload to the render context, every mesh that only visual geoms use (``contype == conaffinity == 0``) to about
``budget`` faces with quadric edge collapse (``fast-simplification``, the pyvista project's wrapper of
Fast-Quadric-Mesh-Simplification; picked over pyfqmr / meshoptimizer / pymeshlab because it returns its collapse
history, which is what lets each kept face keep its own normals and texture coordinates, below).

Why in the compiled model rather than by rewriting the scene XML before compilation: a recompiled model would derive
body inertias from the new visual geometry (MuJoCo infers inertia from every geom with mass), so physics would
change; the compiled model's inertias, collision meshes (``mesh_graph``, polygons) and every physics field stay
untouched here. Only the visual-only meshes' ``mesh_face`` / ``mesh_facenormal`` / ``mesh_facetexcoord`` prefixes,
their ``mesh_facenum`` and the positions of the vertices the kept faces use are written. No physics computation
reads those for geoms that never collide (tested bit for bit in ``tests/test_mesh_detail.py``). Ray casts
(``mj_ray``, rangefinders) against visual geoms would see the reduced faces; LIBERO uses none.

A mesh that a colliding geom also uses is never reduced: a compiled model cannot gain the duplicate mesh a visual
copy would need without a recompile (see above). None of the LIBERO scenes measured has such a mesh; the report
counts them.

How one mesh is reduced: MuJoCo stores LIBERO's meshes as triangle soups (each face its own three vertices, normals
and texture coordinates), so positions are first welded (exact duplicates merged), the welded mesh is simplified,
and its collapse history is replayed to map each welded vertex to its survivor. Each original face is mapped
through that; the ones that do not degenerate are the simplified mesh (the same faces ``fast-simplification``
returns). Each survivor is stored in the
slot of one original corner vertex, at the simplifier's position. Each kept face keeps its own corners' normal and
texture-coordinate indices (measured against giving a moved corner the survivor's nearest-in-texture-space
attributes: that was further from the full-detail frames, mean pixel difference 9.2 vs 6.9 on libero_10 task 0).
Results are cached under
``<cache_root>/mesh_lod/`` keyed by a hash of the source mesh, the budget and the algorithm version, so a changed
budget, mesh or simplifier never reuses old faces.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lightning_vrob._checks import is_int

__all__ = [
    "MIN_FACE_BUDGET",
    "MeshDetailReport",
    "mesh_detail_tag",
    "parse_mesh_detail",
    "reduce_visual_meshes",
    "visual_only_meshes",
]

MIN_FACE_BUDGET = 16
"""Smallest face budget accepted (below it meshes lose their shape entirely)."""

_ALGO_VERSION = "fqms-replay-v5"  # part of the cache key: bump when the reduction changes


def parse_mesh_detail(value: Any, name: str = "mesh_detail") -> int | None:
    """``"full"`` / None -> None (meshes as authored); an int >= 16 -> that face budget per visual mesh.

    Accepts the tag form ``"faces<=N"`` (what :func:`mesh_detail_tag` writes into data files) and digit strings
    (``"1000"``, from a command line) as well.

    Raises:
        ValueError: anything else, naming ``name``.
    """
    if value is None or value == "full":
        return None
    if isinstance(value, str):
        text = value[len("faces<=") :] if value.startswith("faces<=") else value
        value = int(text) if text.isdigit() else value
    if not is_int(value, MIN_FACE_BUDGET, numpy=True):
        raise ValueError(
            f"{name}: expected 'full' or a face budget per visual mesh (an int >= {MIN_FACE_BUDGET}), got {value!r}"
        )
    return int(value)


def mesh_detail_tag(value: Any) -> str:
    """The render-detail token recorded with data and results: ``"full"`` or ``"faces<=N"``."""
    budget = parse_mesh_detail(value)
    return "full" if budget is None else f"faces<={budget}"


@dataclass
class MeshDetailReport:
    """What :func:`reduce_visual_meshes` changed.

    Attributes:
        budget: the face budget per visual mesh.
        reduced: names of the meshes that were decimated.
        faces_before: faces of all visual-only meshes before.
        faces_after: the same after.
        shared: meshes above the budget left at full detail because a colliding geom uses them too.
        cache_hits: reduced meshes read from the cache instead of simplified.
        changed_ids: mesh ids whose data changed (a live render context must re-upload them).
    """

    budget: int
    reduced: list[str] = field(default_factory=list)
    faces_before: int = 0
    faces_after: int = 0
    shared: list[str] = field(default_factory=list)
    cache_hits: int = 0
    changed_ids: list[int] = field(default_factory=list)


def _mj() -> Any:
    from lightning_vrob._optional import require

    return require("mujoco", "sim", "mesh level of detail")


def visual_only_meshes(model: Any) -> tuple[set[int], set[int]]:
    """(meshes used only by non-colliding geoms, meshes used by at least one colliding geom)."""
    mujoco = _mj()
    m = getattr(model, "_model", model)
    is_mesh = m.geom_type == mujoco.mjtGeom.mjGEOM_MESH
    visual = (m.geom_contype == 0) & (m.geom_conaffinity == 0)
    ids = m.geom_dataid
    colliding = {int(i) for i in ids[is_mesh & ~visual]}
    vis = {int(i) for i in ids[is_mesh & visual]} - colliding
    return vis, colliding & {int(i) for i in ids[is_mesh & visual]}


def _cache_dir(cache_dir: str | os.PathLike | None) -> Path:
    if cache_dir is not None:
        return Path(cache_dir)
    from lightning_vrob._cache import cache_root

    return cache_root() / "mesh_lod"


def _key(parts: Iterable[np.ndarray], budget: int) -> str:
    import fast_simplification

    h = hashlib.sha256()
    for part in parts:
        h.update(np.ascontiguousarray(part).tobytes())
    h.update(f"{budget}|{_ALGO_VERSION}|{getattr(fast_simplification, '__version__', '?')}".encode())
    return h.hexdigest()[:32]


def _proper(tri: np.ndarray) -> np.ndarray:
    return (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])


def _simplify(verts: np.ndarray, faces: np.ndarray, budget: int) -> dict[str, np.ndarray]:
    """Reduce one mesh (local indices: ``verts`` (V, 3), ``faces`` (F, 3)) to about ``budget`` faces.

    Returns:
        ``kept`` (original face ids), ``face`` (their new vertex indices), ``slot`` / ``pos`` (vertex slots
        written and their positions).
    """
    from lightning_vrob._optional import require

    fs = require("fast_simplification", "sim", "mesh level of detail")
    uniq, inv = np.unique(verts, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    welded = inv[faces].astype(np.int32)
    # faces that welding made degenerate (zero area: two corners at one position) draw nothing and stall the
    # simplifier (seen on UV spheres' poles): they are left out
    live = np.flatnonzero(_proper(welded))
    points = uniq.astype(np.float64)
    _, _, collapses = fs.simplify(points, welded[live], target_count=int(budget), return_collapses=True)
    pts, _, mapping = fs.replay_simplification(points, welded[live], collapses)
    mapped = mapping[welded[live]]
    kept_live = np.flatnonzero(_proper(mapped))
    kept, mapped = live[kept_live], mapped[kept_live]
    n_out = int(mapping.max()) + 1
    # each output vertex goes into the slot of the first corner vertex of one welded vertex merged into it (which one
    # does not matter: the slot gets the output position, and the faces keep their own normals and texcoords)
    first = np.empty(len(uniq), dtype=np.int64)
    first[inv[::-1]] = np.arange(len(inv))[::-1]
    members = np.zeros(n_out, dtype=np.int64)
    members[mapping[::-1]] = np.arange(len(mapping))[::-1]
    used = np.unique(mapped)
    slot_of = np.full(n_out, -1, dtype=np.int64)
    slot_of[used] = first[members[used]]
    return {
        "kept": kept.astype(np.int64),
        "face": slot_of[mapped].astype(np.int32),
        "slot": slot_of[used].astype(np.int64),
        "pos": pts[used].astype(np.float32),
    }


def _load_or_make(path: Path, verts: np.ndarray, faces: np.ndarray, budget: int) -> tuple[dict[str, np.ndarray], bool]:
    names = ("kept", "face", "slot", "pos")
    if path.is_file():
        try:
            with np.load(path) as z:
                return {k: z[k] for k in names}, True
        except (OSError, ValueError, KeyError):
            pass  # a damaged entry is recomputed and replaced
    out = _simplify(verts, faces, budget)
    try:  # atomic write: a concurrent worker reads either nothing or a whole file
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp.npz")
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **out)
        os.replace(tmp, path)
    except OSError:
        pass  # an unwritable cache only costs the recomputation next time
    return out, False


def reduce_visual_meshes(
    model: Any, budget: Any, *, cache_dir: str | os.PathLike | None = None, meshes: Iterable[int] | None = None
) -> MeshDetailReport:
    """Decimate, in place, every visual-only mesh of a compiled model above ``budget`` faces to ``budget`` faces.

    ``budget`` is the simplifier's target: a mesh it cannot reduce that far (rare; a tangle of tiny parts) keeps
    the faces it reached, which the report's ``faces_after`` counts.

    Call it before the render context is made, or re-upload ``report.changed_ids`` with ``mujoco.mjr_uploadMesh``
    afterwards. Idempotent: a mesh already within the budget is left alone.

    Args:
        model: ``mujoco.MjModel`` or robosuite's wrapper.
        budget: faces per visual mesh (int >= 16).
        cache_dir: where reduced meshes are cached (default ``<cache_root>/mesh_lod``).
        meshes: restrict to these mesh ids (default: every visual-only mesh).

    Returns:
        A :class:`MeshDetailReport`.

    Raises:
        ValueError: ``budget`` is not an int >= 16.
    """
    budget_i = parse_mesh_detail(budget, "budget")
    if budget_i is None:
        raise ValueError(f"budget: expected an int >= {MIN_FACE_BUDGET}, got {budget!r}")
    m = getattr(model, "_model", model)
    vis, shared = visual_only_meshes(m)
    report = MeshDetailReport(budget_i)
    report.shared = sorted(m.mesh(i).name for i in shared if m.mesh_facenum[i] > budget_i)
    wanted = vis if meshes is None else vis & {int(i) for i in meshes}
    root = _cache_dir(cache_dir)
    for mid in sorted(wanted):
        fa, fn = int(m.mesh_faceadr[mid]), int(m.mesh_facenum[mid])
        report.faces_before += fn
        if fn <= budget_i:
            report.faces_after += fn
            continue
        va, vn = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
        verts = m.mesh_vert[va : va + vn]
        faces = m.mesh_face[fa : fa + fn]
        red, hit = _load_or_make(root / f"{_key([verts, faces], budget_i)}.npz", verts, faces, budget_i)
        n = len(red["kept"])
        if n == 0 or n >= fn:  # nothing gained (or a degenerate mesh): keep it as it is
            report.faces_after += fn
            continue
        normals = m.mesh_facenormal[fa : fa + fn][red["kept"]].copy()  # each kept face keeps its corners' normals
        texcoords = m.mesh_facetexcoord[fa : fa + fn][red["kept"]].copy()  # and texture coordinates
        m.mesh_face[fa : fa + n] = red["face"]
        m.mesh_facenormal[fa : fa + n] = normals
        m.mesh_facetexcoord[fa : fa + n] = texcoords
        m.mesh_vert[va + red["slot"]] = red["pos"]
        m.mesh_facenum[mid] = n
        report.faces_after += n
        report.reduced.append(m.mesh(mid).name)
        report.changed_ids.append(mid)
        report.cache_hits += int(hit)
    return report

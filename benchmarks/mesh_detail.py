"""Mesh level of detail (``SimEnv(mesh_detail=...)``): frame cost and image change, full vs reduced, side by side.

Usage: ``MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/mesh_detail.py [--suites libero_spatial libero_object
libero_goal libero_10 --budgets 2000 1000 500 --repeats 7 --states 6 --out benchmarks/results/mesh_detail.json]``.

For task 0 of each suite, one env per detail (full and each budget) in this process, all reset to init state 30
and driven by the same random actions (physics is identical at every detail, which the script checks state by
state). At ``--states`` points along that trajectory both cameras are rendered at 128 px by every env and
compared with the full-detail frames: mean and largest absolute pixel difference (0-255), PSNR (dB) and SSIM
(torchmetrics, 7x7 Gaussian window). Timing, per round and alternating the order of the envs: one frame pair
(both cameras) and one 8-step chunk (8 control steps + one frame pair, the rollout's pattern); medians over
``--repeats`` rounds. Faces drawn per camera frame (after frustum culling) are counted from the scene.

``--demos N`` also times demo generation (:func:`lightning_vrob.data.generate.generate_task`, one process) on task 0
of the first suite: N demos at full detail and N at each budget (init states 0.. in the same order for each detail, so the
same episodes), seconds per kept demo including the env build.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def _faces_drawn(env) -> int:
    import mujoco

    from lightning_vrob.sim._render import out_of_view_geoms

    rc = env.render_context
    m = rc.model._model
    total = 0
    for cid in env._camera_ids.values():
        hidden = out_of_view_geoms(rc.model, rc.data, cid, scene=rc.scn)
        mesh = (m.geom_type == mujoco.mjtGeom.mjGEOM_MESH) & (rc.vopt.geomgroup[m.geom_group] > 0)
        if hidden is not None:
            mesh &= ~hidden
        total += int(m.mesh_facenum[m.geom_dataid[mesh]].sum())
    return total // len(env._camera_ids)


def _image_stats(ref: np.ndarray, img: np.ndarray) -> dict[str, float]:
    import torch
    from torchmetrics.functional.image import peak_signal_noise_ratio, structural_similarity_index_measure

    d = np.abs(ref.astype(np.int16) - img.astype(np.int16))
    a = torch.from_numpy(ref).permute(2, 0, 1)[None].double() / 255
    b = torch.from_numpy(img).permute(2, 0, 1)[None].double() / 255
    return {
        "mean_abs": float(d.mean()),
        "max_abs": int(d.max()),
        "psnr_db": float(peak_signal_noise_ratio(b, a, data_range=1.0)) if d.any() else float("inf"),
        "ssim": float(structural_similarity_index_measure(b, a, data_range=1.0)),
    }


def measure_suite(suite: str, budgets: list[int], repeats: int, n_states: int, image_size: int) -> dict:
    from lightning_vrob.sim.envs import make_env

    details: list[int | None] = [None, *budgets]
    envs = {d: make_env(suite, 0, image_size=image_size, mesh_detail=d) for d in details}
    try:
        rng = np.random.default_rng(0)
        for env in envs.values():
            env.reset(30)
        faces = {d: _faces_drawn(e) for d, e in envs.items()}
        # image change along one trajectory (the same actions for every env: physics must agree)
        stats: dict[int, list[dict[str, dict[str, float]]]] = {b: [] for b in budgets}
        for k in range(n_states):
            if k:
                action = rng.uniform(-1, 1, 7)
                for _ in range(12):
                    for env in envs.values():
                        env.step(action)
            states = {d: e.get_state() for d, e in envs.items()}
            for d, s in states.items():
                if not np.array_equal(s, states[None]):
                    raise SystemExit(f"{suite}: state differs at detail {d} (physics must not change)")
            ref = envs[None].render()
            for b in budgets:
                img = envs[b].render()
                stats[b].append({v: _image_stats(ref[v], img[v]) for v in ref})
        # timing: frame pair and 8-step chunk, alternating order
        pair = {d: [] for d in details}
        chunk = {d: [] for d in details}
        for r in range(repeats):
            order = details if r % 2 == 0 else details[::-1]
            for d in order:
                env = envs[d]
                env.reset(30)
                env.render()  # warm
                t0 = time.perf_counter()
                env.render()
                t1 = time.perf_counter()
                act = np.random.default_rng(r).uniform(-1, 1, (8, 7))
                t2 = time.perf_counter()
                for a in act:
                    env.step(a)
                env.render()
                t3 = time.perf_counter()
                pair[d].append((t1 - t0) * 1e3)
                chunk[d].append((t3 - t2) * 1e3)
        out = {"faces_per_frame": {}, "pair_ms": {}, "chunk_ms": {}, "image": {}}
        for d in details:
            key = "full" if d is None else str(d)
            out["faces_per_frame"][key] = faces[d]
            out["pair_ms"][key] = statistics.median(pair[d])
            out["chunk_ms"][key] = statistics.median(chunk[d])
        for b in budgets:
            agg = {}
            for view in ("third", "wrist"):
                rows = [s[view] for s in stats[b]]
                agg[view] = {
                    "mean_abs": statistics.mean(r["mean_abs"] for r in rows),
                    "max_abs": max(r["max_abs"] for r in rows),
                    "psnr_db": statistics.mean(r["psnr_db"] for r in rows),
                    "ssim": statistics.mean(r["ssim"] for r in rows),
                    "ssim_min": min(r["ssim"] for r in rows),
                }
            out["image"][str(b)] = agg
        return out
    finally:
        for env in envs.values():
            env.close()


def time_demos(suite: str, budgets: list[int], n: int, image_size: int) -> dict[str, float]:
    """Seconds per generated demo at each detail (the expert's physics, then both cameras at every step)."""
    from lightning_vrob.data.generate import generate_task

    out: dict[str, float] = {}
    details: list[int | None] = [None, *budgets]
    with tempfile.TemporaryDirectory() as tmp:
        for k, d in enumerate(details):
            rep = generate_task(suite, 0, n, Path(tmp) / str(k), image_size=image_size, mesh_detail=d)
            if rep.kept != n:
                raise SystemExit(f"demo timing: the expert kept {rep.kept} of {n} demos at detail {d}")
            out["full" if d is None else str(d)] = rep.wall_s / n
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suites", nargs="+", default=["libero_spatial", "libero_object", "libero_goal", "libero_10"])
    p.add_argument("--budgets", type=int, nargs="+", default=[2000, 1000, 500])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--states", type=int, default=6)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    p.add_argument("--demos", type=int, default=0, help="also time generating this many demos per detail")
    a = p.parse_args(argv)
    results = {
        "threads": os.environ.get("OMP_NUM_THREADS"),
        "image_size": a.image_size,
        "suites": {s: measure_suite(s, a.budgets, a.repeats, a.states, a.image_size) for s in a.suites},
    }
    if a.demos:
        results["s_per_demo"] = time_demos(a.suites[0], a.budgets, a.demos, a.image_size)
        print("seconds per generated demo:", {k: round(v, 2) for k, v in results["s_per_demo"].items()})
    for suite, r in results["suites"].items():
        print(f"\n{suite} task 0 (faces per frame, ms per frame pair, ms per 8-step chunk; medians)")
        for key in r["pair_ms"]:
            ratio = r["pair_ms"]["full"] / r["pair_ms"][key]
            print(
                f"  {key:>5}: {r['faces_per_frame'][key]:>7,} faces  pair {r['pair_ms'][key]:6.1f} ms ({ratio:4.1f}x)"
                f"  chunk {r['chunk_ms'][key]:6.1f} ms ({r['chunk_ms']['full'] / r['chunk_ms'][key]:4.2f}x)"
            )
        for b, img in r["image"].items():
            cells = "  ".join(
                f"{v}: mean {s['mean_abs']:.2f} max {s['max_abs']} PSNR {s['psnr_db']:.1f} SSIM {s['ssim']:.3f}"
                for v, s in img.items()
            )
            print(f"  image vs full at {b:>5}: {cells}")
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = a.out.with_suffix(".tmp")
        tmp.write_text(json.dumps(results, indent=2), encoding="utf-8")
        os.replace(tmp, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

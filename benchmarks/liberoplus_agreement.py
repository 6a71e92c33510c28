"""How closely the library's official LIBERO-Plus variants match the upstream env code's (the recorded fixture).

    python benchmarks/liberoplus_agreement.py [--fixture tests/fixtures/liberoplus] [--json out.json]

For every variant that the upstream run built (``benchmarks/liberoplus_upstream.py``, run in LIBERO-Plus's own venv),
the library builds the same task with :func:`lightning_vrob.sim.liberoplus_env.make_liberoplus_env` at full mesh
detail, resets it to init state 0 with no wait steps (upstream's ``set_init_state``), then runs the 10 dummy steps
upstream ran. It prints, per task, the largest absolute difference of the agentview camera pose, the controller's
nullspace target, the flattened MuJoCo state after the reset and after 10 steps, and of both cameras' frames
(after the reset and after step 10; noise tasks with the library's noise, its generator seeded as upstream
seeded NumPy's). It also replays upstream's noise-function cases. ``tests/test_liberoplus_upstream.py`` asserts the
same comparisons. When the fixture folder also holds ``assets_upstream.json`` (the light and background variants
upstream built from ``benchmarks/fake_liberoplus_assets.py``'s folder), that folder is written again to a
temporary directory from LIBERO's assets, checked against the recorded digest, and those variants are compared
too (``tests/test_liberoplus_assets.py`` asserts them).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from lightning_vrob.sim.liberoplus_noise import NOISE_KINDS, liberoplus_noise  # noqa: E402

FIXTURE = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "liberoplus"
FAKE_ASSETS = Path(__file__).resolve().parent / "fake_liberoplus_assets.py"


def load_fixture(folder: str | Path = FIXTURE) -> tuple[dict[str, Any], Any]:
    folder = Path(folder)
    meta = json.loads((folder / "upstream.json").read_text())
    return meta, np.load(folder / "upstream.npz")


def noise_cases(meta: dict[str, Any], arrays: Any) -> list[dict[str, Any]]:
    """Replay each recorded noise-function case: the largest pixel difference to upstream's output."""
    seed, out = int(meta["noise_functions"]["seed"]), []
    for case in meta["noise_functions"]["cases"]:
        if not case.get("ok"):
            continue
        level = NOISE_KINDS.index(case["fn"]) * 10 + int(case["severity"])
        ours = liberoplus_noise(arrays[case["input"]], level, np.random.RandomState(seed))
        diff = np.abs(ours.astype(int) - arrays[case["output"]].astype(int))
        out.append({"fn": case["fn"], "severity": case["severity"], "size": case["size"], "max": int(diff.max()),
                    "mean": float(diff.mean())})  # fmt: skip
    return out


def _maxdiff(a: Any, b: Any) -> float:
    return float(np.max(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))))


def _pixels(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    d = np.abs(a.astype(int) - b.astype(int))
    return {"max": int(d.max()), "mean": round(float(d.mean()), 4)}


def compare_task(
    entry: dict[str, Any],
    arrays: Any,
    wait_action: list[float],
    *,
    fast_render: bool = False,
    frames: bool = True,
    assets_root: str | Path | None = None,
) -> dict[str, Any]:
    """Build one recorded variant in the library and compare it with upstream's recording.

    ``fast_render=False`` renders with MSAA as upstream does (the library's default ``fast_render=True`` turns it
    off: edges differ by up to ~200/255 on ~8 % of the pixels); ``frames=False`` compares states only;
    ``assets_root``: the assets folder a light or background variant is built from.
    """
    from lightning_vrob.sim.liberoplus import liberoplus_tasks
    from lightning_vrob.sim.liberoplus_env import LiberoPlusNoise, make_liberoplus_env

    task = next(t for t in liberoplus_tasks(entry["axis"], entry["suite"]) if t.name == entry["name"])
    a = entry["arrays"]
    env = make_liberoplus_env(
        task,
        image_size=int(entry.get("camera_size", 128)),
        wait_steps=0,
        fast_render=fast_render,
        render=frames,
        assets_root=assets_root,
    )
    try:
        shift = LiberoPlusNoise(task.params["noise"], 1234) if task.axis == "noise" else None
        env.reset(0, shift=shift)  # the shift seeds its generator here; render_raw() below shows no noise
        res: dict[str, Any] = {"id": entry["id"], "axis": task.axis, "suite": task.suite}
        model = env.sim.model
        cid = model.camera_name2id("agentview")
        cam = entry["cameras"]["agentview"]
        res["cam_pos"] = _maxdiff(model.cam_pos[cid], cam["cam_pos"])
        q = np.asarray(model.cam_quat[cid])
        res["cam_quat"] = min(_maxdiff(q, cam["cam_quat"]), _maxdiff(-q, cam["cam_quat"]))  # q and -q: one rotation
        res["initial_joint"] = _maxdiff(env.raw_env.robots[0].controller.initial_joint, arrays[a["initial_joint"]])
        res["state_init"] = _maxdiff(env.get_state(), arrays[a["state_init"]])
        if frames:
            raw = env.render_raw()
            res["agentview_init"] = _pixels(raw["third"], arrays[a["agentview_init"]])
            res["wrist_init"] = _pixels(raw["wrist"], arrays[a["wrist_init"]])
        for step in range(1, 11):
            env.step(np.asarray(wait_action))
            if not frames:
                continue
            shown = env.render()  # upright, the shift's noise applied (one draw per step, as upstream)
            if f"agentview_step{step}" in a:  # the repository's fixture keeps step 10 (trimmed for size)
                res[f"agentview_step{step}"] = _pixels(shown["third"][::-1, ::-1], arrays[a[f"agentview_step{step}"]])
                res[f"wrist_step{step}"] = _pixels(shown["wrist"][::-1, ::-1], arrays[a[f"wrist_step{step}"]])
        res["state_step10"] = _maxdiff(env.get_state(), arrays[a["state_step10"]])
        return res
    finally:
        env.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--fixture", default=str(FIXTURE))
    p.add_argument("--json", default=None)
    p.add_argument("--fast-render", action="store_true", help="MSAA off, the library's default render setting")
    args = p.parse_args()
    meta, arrays = load_fixture(args.fixture)
    rows = noise_cases(meta, arrays)
    for r in rows:
        print(f"noise {r['fn']:<14} s{r['severity']:<3} {r['size']} px: max {r['max']}, mean {r['mean']:.4f}")
    tasks = []
    for entry in meta["tasks"]:
        if not entry.get("ok") or entry["axis"] == "base":
            continue
        r = compare_task(entry, arrays, meta["wait_action"], fast_render=args.fast_render)
        tasks.append(r)
        print(json.dumps(r))
    assets_fixture = Path(args.fixture) / "assets_upstream.json"
    if assets_fixture.is_file():
        from libero.libero import get_libero_path

        spec = importlib.util.spec_from_file_location("fake_liberoplus_assets", FAKE_ASSETS)
        fake = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(fake)
        meta_a = json.loads(assets_fixture.read_text())
        arrays_a = np.load(Path(args.fixture) / "assets_upstream.npz")
        with tempfile.TemporaryDirectory(prefix="fake_liberoplus_") as tmp:
            folder = fake.make_fake_assets(Path(tmp) / "assets", get_libero_path("assets"))
            if fake.folder_digest(folder) != meta_a["fake_assets"]["digest"]:
                raise SystemExit(f"{FAKE_ASSETS} wrote a folder other than the one {assets_fixture} was recorded from")
            for entry in meta_a["tasks"]:
                if entry.get("ok"):
                    r = compare_task(entry, arrays_a, meta_a["wait_action"], fast_render=args.fast_render,
                                     assets_root=folder)  # fmt: skip
                    tasks.append(r)
                    print(json.dumps(r))
    if args.json:
        Path(args.json).write_text(json.dumps({"noise": rows, "tasks": tasks}, indent=1))


if __name__ == "__main__":
    main()

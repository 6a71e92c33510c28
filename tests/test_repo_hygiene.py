"""Repository hygiene: no model weights or checkpoints in git, no large files.

Checkpoints are recomputed (the collapse study retrains a finished run and checks its log) or kept locally in an
ignored folder; once committed, even a deleted one stays in every clone's history. These tests read the index
(``git ls-files``), so they fail as soon as such a file is staged, not only once it is committed.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MAX_BYTES = 2 * 1024 * 1024  # 2 MB
CHECKPOINT_SUFFIXES = (".pt", ".pth", ".ckpt", ".safetensors", ".bin")
COMPRESSED_SUFFIXES = ("", ".xz", ".gz", ".bz2", ".zst", ".lzma")
_CHECKPOINT_RE = re.compile(
    r"\.(?:pt|pth|ckpt|safetensors|bin)(?:\.(?:xz|gz|bz2|zst|lzma))?(?:\.tmp)?$",
    re.IGNORECASE,
)
# Ignore rules that keep the files above out of the index (`git check-ignore` must match each example path).
IGNORED_EXAMPLES = (
    "model.pt",
    "model.pth",
    "model.pt.xz",
    "epoch=0-step=10.ckpt",
    "model.safetensors",
    "benchmarks/results/collapse_study/stash/sft_s0/step=2000.pt.xz",
    "stash/anything",
)


def _git(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def tracked() -> list[str]:
    """Paths in git's index, relative to the repository root (skips outside a git checkout)."""
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    top = _git("rev-parse", "--show-toplevel")
    if top.returncode != 0 or Path(top.stdout.strip()).resolve() != REPO:
        pytest.skip("not a git checkout of this repository (e.g. an sdist or a copied tree)")
    out = _git("ls-files", "-z")
    assert out.returncode == 0, out.stderr
    return [p for p in out.stdout.split("\0") if p]


def is_checkpoint_like(path: str) -> bool:
    """A weights / checkpoint file name, also compressed (``.pt.xz``, ``.ckpt.gz``, ...)."""
    return _CHECKPOINT_RE.search(path) is not None


@pytest.mark.parametrize(
    "name",
    [f"dir/step=5{ext}{comp}" for ext in CHECKPOINT_SUFFIXES for comp in COMPRESSED_SUFFIXES] + ["A.PT", "x.pt.tmp"],
)
def test_checkpoint_names_are_recognised(name: str) -> None:
    assert is_checkpoint_like(name)


@pytest.mark.parametrize("name", ["docs/img/curves.png", "script.py", "a.jsonl", "prompt.txt", "binary.md"])
def test_other_names_are_not_checkpoints(name: str) -> None:
    assert not is_checkpoint_like(name)


def test_no_checkpoint_like_file_is_tracked(tracked: list[str]) -> None:
    bad = sorted(p for p in tracked if is_checkpoint_like(p))
    assert not bad, (
        f"checkpoint / weight files are tracked by git: {bad}. Remove them from the index (git rm --cached ...); "
        "checkpoints are recomputed or kept in an ignored folder (stash/), never committed"
    )


def _index_sizes() -> dict[str, int]:
    """Path -> size in bytes of the blob git's index holds for it (what a commit would store)."""
    staged = _git("ls-files", "-s", "-z")
    assert staged.returncode == 0, staged.stderr
    entries = [line.split("\t", 1) for line in staged.stdout.split("\0") if line]
    objects = [(meta.split()[1], path) for meta, path in entries if not meta.startswith("160000")]  # no submodules
    sizes = subprocess.run(
        ["git", "-C", str(REPO), "cat-file", "--batch-check=%(objectsize)"],
        input="".join(f"{obj}\n" for obj, _ in objects),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert sizes.returncode == 0, sizes.stderr
    return {path: int(n) for (_, path), n in zip(objects, sizes.stdout.split(), strict=True)}


def test_no_tracked_file_is_over_2_mb(tracked: list[str]) -> None:
    big = {p: n for p, n in sorted(_index_sizes().items()) if n > MAX_BYTES}
    assert not big, f"tracked files over {MAX_BYTES} bytes (2 MB): {big}"


def test_checkpoints_are_ignored(tracked: list[str]) -> None:
    out = _git("check-ignore", "--no-index", "--verbose", "--non-matching", *IGNORED_EXAMPLES)
    assert out.returncode in (0, 1), out.stderr
    not_ignored = [line.split("\t")[-1] for line in out.stdout.splitlines() if line.startswith("::")]
    assert not not_ignored, f".gitignore does not cover: {not_ignored}"

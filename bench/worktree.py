"""A git revision checked out beside this one for side-by-side benchmarks (bench.iteration,
bench.learning): `with revision_tree(root, rev, parent) as tree: ...` adds a detached worktree
under `parent` and removes it on the way out, whatever happened inside."""
from __future__ import annotations

import subprocess
from contextlib import contextmanager
from pathlib import Path


class WorktreeError(RuntimeError):
    """`git worktree add` failed (an unknown revision, a dirty lock); the message is git's."""


@contextmanager
def revision_tree(root: Path, rev: str, parent: Path):
    tree = Path(parent) / "baseline"
    p = subprocess.run(["git", "worktree", "add", "--detach", str(tree), rev], cwd=root,
                       capture_output=True, text=True)
    if p.returncode != 0:
        raise WorktreeError(f"git worktree add {rev} failed: {p.stderr.strip()}")
    try:
        yield tree
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=root, capture_output=True)

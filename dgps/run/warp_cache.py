"""Seeding a job's own Warp kernel cache from the main one.

Parallel jobs (Hydra's joblib/submitit launchers, `bench.learning --jobs`) each get a cache of
their own, so that two processes never build into one. Empty, such a cache makes every job
compile every module again (38-51 s each on this project's CPU kernels) although the main cache
holds them. `seed_cache` puts the main cache's compiled modules into the job's before Warp starts,
so a job compiles only what the main cache lacks.

Layout (Warp 1.x): `<cache root>/<warp version>/<module>_<hash>/` with the module's source, object
and meta files; the hash covers the module's code and options, so a module directory of one tree
is valid for any other tree that has the same module. Files are hard-linked where the file system
allows (no copy, no extra space) and copied otherwise. A link is safe: Warp never writes a cached
file in place; it builds into a directory of its own and renames it, or `os.replace`s single
files, which gives the job's name a new file and leaves the main cache's untouched.
"""
from __future__ import annotations

import os
import re
import shutil
import sys
from pathlib import Path

__all__ = ["seed_cache", "warp_cache_in_use"]

# a module Warp is building right now: `<module dir>_p<pid>_t<thread id>`, renamed when complete
_IN_PROGRESS = re.compile(r"_p\d+_t\d+$")


def warp_cache_in_use() -> str | None:
    """The kernel cache folder of this process's Warp, None while Warp has not started (it reads
    WARP_CACHE_PATH once, at start: a launcher's worker process that ran a job before keeps that
    job's cache, and seeding another would fill a folder nobody reads)."""
    warp = sys.modules.get("warp")
    return None if warp is None else getattr(warp.config, "kernel_cache_dir", None)


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:  # another file system, or links not allowed
        shutil.copy2(src, dst)


def _version_dirs(root: Path) -> list[Path]:
    """Warp's per-version folders of a cache root ('1.19.0'); the jobs' caches that may live inside
    the main one (`job0`, `learning_job1`) do not start with a digit."""
    return [d for d in sorted(root.iterdir()) if d.is_dir() and d.name[:1].isdigit()]


def seed_cache(main: Path | str, job: Path | str) -> list[Path]:
    """Put every compiled module of the cache root `main` that the cache root `job` lacks into
    `job` (hard links, else copies). A module the job already has is never touched, nor one
    still being built in `main`. Each module appears whole or not at all (assembled under a
    temporary name, then renamed), so a job killed mid-seed leaves nothing half-copied that Warp
    would trust. Returns the module directories added to `job`."""
    main, job = Path(main), Path(job)
    if not main.is_dir() or main.resolve() == job.resolve():
        return []
    added = []
    for version in _version_dirs(main):
        modules = [m for m in sorted(version.iterdir()) if m.is_dir() and not _IN_PROGRESS.search(m.name)
                   and not m.name.startswith(".")]
        for module in modules:
            target = job / version.name / module.name
            if target.exists():
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = target.parent / f".{module.name}.seed{os.getpid()}"
            shutil.rmtree(tmp, ignore_errors=True)
            try:
                shutil.copytree(module, tmp, copy_function=_link_or_copy)
                os.rename(tmp, target)  # fails if the module appeared meanwhile: theirs is kept
            except OSError:
                shutil.rmtree(tmp, ignore_errors=True)
                continue
            added.append(target)
    return added

"""`lpr cache [--root DIR] [--prune]`: the prepared-sample cache of `lpr train`, `lpr eval` and `lpr calibrate`.

Each folder `root/<preprocessing digest>/<code>` holds the samples one version of the code prepared under one
preprocessing; after an upgrade that changed how scans are read or prepared, the older folders are never read
again. `lpr cache` lists them with their size and whether this version reads them; `--prune` deletes the ones it
does not (including folders of the layout before the <code> level). Entries that are not cache folders are named
and left alone. Do not prune while an older install trains from the same root: its samples would be prepared again.
"""

from __future__ import annotations

import argparse

HELP = "list the prepared-sample cache's folders (size, read by this version or not); --prune deletes the stale ones"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--root", help="the cache root (default: $LPR_CACHE_DIR, else ~/.cache/lpr_ros/prepared)")
    parser.add_argument("--prune", action="store_true", help="delete the folders this version never reads")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from lpr_core.datasets.cache import cache_folders, default_cache_root, prune

    root = Path(args.root) if args.root else default_cache_root()
    folders, unknown = cache_folders(root)
    for f in folders:
        state = "current" if f.current else "stale (older code)"
        print(f"{f.path.relative_to(root)}  {state:<18}  {f.sequences:>4} sequences  {f.files:>7} files  {_size(f.bytes):>9}")
    for entry in unknown:
        print(f"{entry.relative_to(root)}  not a cache folder: left alone")
    stale = [f for f in folders if not f.current]
    summary = (f"{root}: {len(folders)} folder(s), {_size(sum(f.bytes for f in folders))}; "
               f"{len(stale)} stale, {_size(sum(f.bytes for f in stale))}")
    if not args.prune:
        print(summary + ("; `lpr cache --prune` deletes them" if stale else ""))
        return 0
    freed = prune(folders)
    print(summary + f"; deleted {len(stale)}, {_size(freed)} freed")
    return 0


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB"):
        if n < 1000:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} GB"

"""``athena-ros cache du|prune``: the feature store's keys, their sizes and last use; remove
keys (:mod:`athena_ros.influence.store_budget`, the same eviction a write under
``store.max_gb`` does: whole keys, least recently used first, never one a live curation holds
open, a kill leaving no half key)."""

from __future__ import annotations

import argparse
import re
import time
from pathlib import Path

_UNITS = {"s": 1, "m": 60, "h": 3600, "d": 86400, "w": 7 * 86400}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    du = sub.add_parser("du", help="list the keys with their size, entries and last use")
    prune = sub.add_parser("prune", help="remove whole keys, least recently used first")
    for p in (du, prune):
        p.add_argument("cache", nargs="?", type=Path, default=None,
                       help="the feature store root (a curation's --cache-dir, or "
                       "<bags>_report/features); default: the one of --bags")
        p.add_argument("--bags", type=Path, default=None,
                       help="a dataset: its default cache (store.root of --config, else "
                       "<bags>_report/features)")
        p.add_argument("--config", type=Path, default=None,
                       help="influence config YAML (default: config/influence.yaml if present)")
    what = prune.add_argument_group("what to remove (any of them)")
    what.add_argument("--all", action="store_true", help="every key")
    what.add_argument("--older-than", default=None, metavar="AGE",
                      help="keys unused for AGE: a number with s, m, h, d or w (e.g. 7d)")
    what.add_argument("--to-gb", type=float, default=None, metavar="GB",
                      help="as many keys as it takes to bring the store down to GB")
    prune.add_argument("--dry-run", action="store_true", help="say what would go, remove nothing")


def _parse_age(text: str) -> float:
    """Seconds of ``7d``, ``12h``, ``30m``, ``90s`` or a bare number of seconds."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([smhdw]?)\s*", text)
    if not m:
        raise ValueError(f"--older-than {text!r}: a number with s, m, h, d or w, e.g. 7d")
    return float(m.group(1)) * _UNITS[m.group(2) or "s"]


def _root(args: argparse.Namespace) -> Path:
    if args.cache is not None:
        return args.cache
    if args.bags is None:
        raise ValueError("name the store (CACHE) or its dataset (--bags)")
    from athena_ros.curation.job import feature_cache, report_dir
    from athena_ros.curation.launch import load_config

    return feature_cache(load_config(args.config), report_dir(args.bags), None)


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return ""


def _age(seconds: float) -> str:
    for unit, span in (("d", 86400), ("h", 3600), ("m", 60)):
        if seconds >= span:
            return f"{seconds / span:.0f}{unit} ago"
    return f"{seconds:.0f}s ago"


def _du(root: Path) -> int:
    from athena_ros.influence.store_budget import keys, usage

    found, now = keys(root), time.time()
    print(f"feature store {root}: {len(found)} key(s), {_size(usage(root))} "
          "(least recently used first: evicted first)")
    if not found:
        return 0
    print(f"{'KEY':16}  {'SIZE':>9}  {'ENTRIES':>7}  {'LAST USED':19}  {'AGE':>8}  "
          f"{'OBJECTIVE':14}  {'DTYPE':8}  CHECKPOINT")
    for k in found:
        key = k.key or {}
        used = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(k.last_used))
        dtype = key.get("form") or key.get("dtype", "?")
        print(f"{k.digest:16}  {_size(k.bytes):>9}  {k.entries:>7}  {used:19}  "
              f"{_age(now - k.last_used):>8}  {str(key.get('objective', '?')):14}  "
              f"{str(dtype):8}  {str(key.get('checkpoint', '?'))[:16]}"
              + ("  (in use)" if k.in_use else ""))
    return 0


def _prune(root: Path, args: argparse.Namespace) -> int:
    from athena_ros.influence.store_budget import prune, usage

    if not (args.all or args.older_than or args.to_gb is not None):
        raise ValueError("say what to remove: --all, --older-than AGE or --to-gb GB")
    done = prune(root, everything=args.all,
                 older_than_s=None if args.older_than is None else _parse_age(args.older_than),
                 to_bytes=None if args.to_gb is None else int(args.to_gb * 1e9),
                 dry_run=args.dry_run)
    verb = "would remove" if args.dry_run else "removed"
    for k in done.removed:
        print(f"{verb} {k.digest} ({_size(k.bytes)}, {k.entries} entries)")
    for k in done.in_use:
        print(f"kept {k.digest} ({_size(k.bytes)}): a running curation has it open")
    for p in done.leftovers:
        print(f"finished the interrupted eviction {p.name}")
    freed = sum(k.bytes for k in done.removed)
    print(f"{verb} {len(done.removed)} key(s), {_size(freed)}; the store holds "
          f"{_size(usage(root))}")
    return 0


def run(args: argparse.Namespace) -> int:
    try:
        root = _root(args)
        if not root.is_dir():
            raise ValueError(f"{root} is not a feature store directory")
        return _du(root) if args.action == "du" else _prune(root, args)
    except (ValueError, OSError) as exc:
        print(f"athena-ros cache {args.action}: {exc}")
        return 1

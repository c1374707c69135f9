"""``cmtouch inspect PATH... [--skip-corrupt] [--json]``: validate and summarise TFRecords.

Every record of every file is read with both checksums verified and decoded
against the schema (all keys, camera included). The first bad record (bad
checksum, truncation, missing key, wrong dim, byte count that does not match
its dtype) stops the run with exit status 1 and a message naming the file and
the record index. With ``--skip-corrupt`` bad records are skipped, each one is
reported, and the summary counts them; the exit status is then 0 unless no
valid episode was found at all. A missing path exits with status 2.

The summary: episodes per file and in total, episodes per class and per
pose, per-step shapes, sequence lengths, non-finite values per key, and for
files named like the official release (e.g. ``..._train48``) whether the
counts match what the name says.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
from typing import Any

import numpy as np

from cmtouch.data import schema, splits
from cmtouch.data import tfrecord as tfr


def _expand(paths: list[str]) -> tuple[list[str], list[str]]:
    """Files to read: a directory with a ``manifest.json`` gives exactly its shards (sha256-checked,
    through ``cmtouch.data.dataset``), and every unlisted shard-like file under it is named, not read."""
    import warnings as _w

    from cmtouch.data.dataset import MANIFEST_NAME, IgnoredFilesWarning, resolve_dataset

    files: list[str] = []
    notes: list[str] = []
    for p in paths:
        if os.path.isdir(p) and os.path.isfile(os.path.join(p, MANIFEST_NAME)):
            with _w.catch_warnings():
                _w.simplefilter("ignore", IgnoredFilesWarning)
                resolved = resolve_dataset(p, allow_incomplete=True)
            files += resolved.paths
            notes += [f"{f}: not listed in {resolved.manifest}; not read" for f in resolved.ignored]
            if resolved.complete is False:
                notes.append(f"{resolved.manifest}: collection incomplete (complete: false)")
        else:
            files += tfr.expand_paths([p])
    return files, notes


def summarise(
    paths: list[str],
    *,
    skip_corrupt: bool = False,
    check_dims: bool = True,
) -> dict[str, Any]:
    """Reads and validates files; returns the summary.

    Args:
      paths: files or directories.
      skip_corrupt: skip and count bad records instead of raising.
      check_dims: require the contract's widths.

    Returns:
      A JSON-serialisable summary.

    Raises:
      FileNotFoundError: a path does not exist.
      CorruptRecordError: a bad record (``skip_corrupt=False``).
    """
    stats = tfr.ReadStats()
    files, notes = _expand(paths)
    classes: collections.Counter[int] = collections.Counter()
    poses: collections.Counter[int] = collections.Counter()
    per_file_classes: dict[str, collections.Counter[int]] = collections.defaultdict(collections.Counter)
    per_file_poses: dict[str, collections.Counter[int]] = collections.defaultdict(collections.Counter)
    shapes: dict[str, set[tuple[int, ...]]] = collections.defaultdict(set)
    lengths: collections.Counter[int] = collections.Counter()
    nonfinite: collections.Counter[str] = collections.Counter()
    for path, _, ep in tfr.iter_episodes(
        files, skip_corrupt=skip_corrupt, check_dims=check_dims, stats=stats, with_location=True
    ):
        classes[ep[schema.OBJECT_ID]] += 1
        per_file_classes[path][ep[schema.OBJECT_ID]] += 1
        if ep[schema.ORIENTATION_ID] >= 0:
            poses[ep[schema.ORIENTATION_ID]] += 1
            per_file_poses[path][ep[schema.ORIENTATION_ID]] += 1
        for key, value in ep.items():
            if isinstance(value, np.ndarray):
                shapes[key].add(tuple(value.shape[1:]))
                if value.dtype.kind == "f":
                    nonfinite[key] += int(value.size - np.isfinite(value).sum())
        lengths[len(ep[schema.JOINTS_POS])] += 1

    file_rows, warnings = [], list(notes)
    for path in files:
        fs = stats.file(path)
        row: dict[str, Any] = {
            "path": path,
            "bytes": os.path.getsize(path),
            "episodes": fs.records,
            "skipped": fs.skipped,
            "stopped_at_record": fs.stopped_at,
            "classes": len(per_file_classes[path]),
        }
        try:
            release = splits.parse_release_name(path)
        except ValueError:
            release = None
        if release is not None:
            row["release"] = dict(vars(release))
            warnings += _check_release(path, release, fs.records, per_file_classes[path], per_file_poses[path])
        file_rows.append(row)
    return {
        "files": file_rows,
        "episodes": stats.records,
        "skipped": stats.skipped,
        "errors": list(stats.errors),
        "warnings": warnings,
        "classes": {str(k): v for k, v in sorted(classes.items())},
        "poses": {str(k): v for k, v in sorted(poses.items())},
        "sequence_length": {"min": min(lengths), "max": max(lengths)} if lengths else None,
        "shapes": {k: [list(s) for s in sorted(v)] for k, v in sorted(shapes.items())},
        "nonfinite": {k: v for k, v in sorted(nonfinite.items()) if v},
        "crc32c": tfr.CRC32C_BACKEND,
    }


def _check_release(
    path: str,
    release: splits.ReleaseFile,
    count: int,
    classes: collections.Counter[int],
    poses: collections.Counter[int],
) -> list[str]:
    """Compares a release file's counts with what its name says."""
    out = []
    if release.num_episodes is not None and count != release.num_episodes:
        out.append(f"{path}: name says {release.num_episodes} episodes, file holds {count}")
    if release.task == "object" and release.shots is not None:
        uneven = {c: n for c, n in classes.items() if n != release.shots}
        if len(classes) != release.num_classes or uneven:
            out.append(
                f"{path}: name says {release.num_classes} classes × {release.shots} shots, "
                f"found {len(classes)} classes with counts {sorted(set(classes.values()))}"
            )
    if release.task == "pose" and release.shots is not None:
        if len(poses) != release.num_classes or any(n != release.shots for n in poses.values()):
            out.append(
                f"{path}: name says {release.num_classes} poses × {release.shots} shots, "
                f"found {len(poses)} poses with counts {sorted(set(poses.values()))}"
            )
    return out


def _format(summary: dict[str, Any]) -> str:
    lines = []
    for row in summary["files"]:
        extra = f", {row['skipped']} skipped" if row["skipped"] else ""
        if row["stopped_at_record"] is not None:
            extra += f", unreadable from record {row['stopped_at_record']}"
        lines.append(f"{row['path']}: {row['episodes']} episodes, {row['classes']} classes{extra}")
    n_files = len(summary["files"])
    lines.append(
        f"total: {summary['episodes']} episodes in {n_files} file{'s' * (n_files != 1)}, "
        f"{summary['skipped']} skipped"
    )
    if summary["sequence_length"]:
        sl = summary["sequence_length"]
        lines.append(f"sequence_length: {sl['min']}" + (f"..{sl['max']}" if sl["max"] != sl["min"] else ""))
    for name in ("classes", "poses"):
        counts = summary[name]
        if counts:
            body = " ".join(f"{k}:{v}" for k, v in counts.items())
            lines.append(f"{name} ({len(counts)}): {body}")
    shapes = summary["shapes"].items()
    lines.append("shapes (per step): " + "; ".join(f"{k} " + " | ".join(map(str, v)) for k, v in shapes))
    if summary["nonfinite"]:
        lines.append(f"non-finite values: {summary['nonfinite']}")
    for w in summary["warnings"]:
        lines.append(f"warning: {w}")
    for e in summary["errors"]:
        lines.append(f"skipped: {e}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    """Runs ``cmtouch inspect``.

    Args:
      argv: arguments after ``inspect``.

    Returns:
      0 when everything read is valid (or, with ``--skip-corrupt``, when at
      least one valid episode was found), 1 on a corrupt record, 2 on a usage
      error or a missing path.
    """
    parser = argparse.ArgumentParser(prog="cmtouch inspect", description=__doc__.split("\n")[0])
    parser.add_argument("paths", nargs="+", help="TFRecord files or directories of them")
    parser.add_argument("--skip-corrupt", action="store_true", help="skip bad records and report counts")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument(
        "--any-dims", action="store_true", help="accept widths other than the contract's (24/24/15/20, 64×64×3)"
    )
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse exits 2 on usage errors, 0 on --help.
        return int(e.code or 0)
    try:
        summary = summarise(args.paths, skip_corrupt=args.skip_corrupt, check_dims=not args.any_dims)
    except FileNotFoundError as e:
        print(f"cmtouch inspect: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # a manifest-checked directory that does not match its manifest
        print(f"cmtouch inspect: error: {e}", file=sys.stderr)
        return 1
    except schema.CorruptRecordError as e:
        print(f"cmtouch inspect: error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(summary, indent=2) if args.json else _format(summary))
    if summary["skipped"]:
        print(f"cmtouch inspect: skipped {summary['skipped']} corrupt record(s)", file=sys.stderr)
    if summary["episodes"] == 0:
        print("cmtouch inspect: error: no valid episode found", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

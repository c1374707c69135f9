"""Stage outputs: what a stage wrote under figures/, artifacts/ and runs/, with digests.

A record lists the files its stage created or changed (found by comparing the
directories before and after the run, by size and mtime; for an earlier attempt
that did not finish, by mtime since it started) and the executed notebook, each
with size, mtime and sha256. A listed file that is missing, or whose contents
differ, makes the stage run again. A file that a later stage rewrote (a shared
cache) is checked against the latest record that lists it only, so two stages
never rerun each other in turn. Dot-files (locks, temporaries, caches), run
directories moved aside (``*.replaced-<n>``) and the pipeline's own record export
(figures/<preset>/notebooks/) are not outputs.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path
from typing import Any

from cmtouch.files import sha256_file
from cmtouch.pipeline.keys import KEY_FORMAT, shortlist
from cmtouch.pipeline.stage import Context

#: Version of the record's output list (a record without one is rerun: it cannot vouch for its outputs).
OUTPUTS_FORMAT = 1
#: Slack for the coarse file-system clock when an earlier, unfinished attempt's start decides what it wrote.
_MTIME_SLACK_NS = 50_000_000
#: A run directory that pretraining moves aside (``<out>.replaced-<n>``, never deleted): kept, not an output.
_REPLACED_RE = re.compile(r"\.replaced-\d+$")


def _roots(ctx: Context) -> dict[str, Path]:
    return {"figures": ctx.figures_dir, "artifacts": ctx.artifacts_dir, "runs": ctx.runs_dir}


def _output_path(ctx: Context, key: str) -> Path:
    root, _, rel = key.partition("/")
    return _roots(ctx)[root] / rel


def snapshot(ctx: Context) -> dict[str, tuple[int, int]]:
    """Output key (``figures/<rel>``, ``artifacts/<rel>``) → (size, mtime_ns) of every file a stage may write.

    Symlinks count as themselves (``lstat``: a link into a release is not followed).
    """
    roots = {name: path for name, path in _roots(ctx).items() if name != "runs"}
    skip = {os.path.realpath(p) for p in (ctx.runs_dir, ctx.figures_dir / "notebooks")}
    resolved = {name: os.path.realpath(p) for name, p in roots.items()}
    out: dict[str, tuple[int, int]] = {}
    for name, root in roots.items():
        others = {r for n, r in resolved.items() if n != name} | skip
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and not _REPLACED_RE.search(d)
                                 and os.path.realpath(os.path.join(dirpath, d)) not in others)
            for fname in filenames:
                if fname.startswith("."):
                    continue
                full = os.path.join(dirpath, fname)
                try:
                    st = os.lstat(full)
                except FileNotFoundError:
                    continue
                out[f"{name}/{os.path.relpath(full, root)}"] = (st.st_size, st.st_mtime_ns)
    return out


def _digest(path: Path) -> dict[str, Any]:
    st = os.lstat(path)
    if stat.S_ISLNK(st.st_mode):
        return {"link": os.readlink(path), "bytes": st.st_size, "mtime_ns": st.st_mtime_ns}
    return {"bytes": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": sha256_file(path)}


def _output_state(path: Path, want: dict[str, Any]) -> str | None:
    """None when ``path`` still holds what ``want`` (a record's digest) says, else ``missing`` / ``changed``."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return "missing"
    if "link" in want:
        return None if stat.S_ISLNK(st.st_mode) and os.readlink(path) == want["link"] else "changed"
    if stat.S_ISLNK(st.st_mode) or st.st_size != want.get("bytes"):
        return "changed"
    if st.st_mtime_ns == want.get("mtime_ns"):
        return None
    return None if sha256_file(path) == want.get("sha256") else "changed"  # touched, perhaps not changed


def output_reasons(ctx: Context, name: str, record: dict, latest: dict[str, str], out: Path) -> list[str]:
    """Why the outputs ``record`` lists no longer vouch for the stage (empty: they do)."""
    outputs = record.get("outputs")
    components = record.get("components")
    if not isinstance(components, dict) or components.get("format") != KEY_FORMAT:
        return []  # named already: "record from an older pipeline (no component hashes)"
    if record.get("outputs_format") != OUTPUTS_FORMAT or not isinstance(outputs, dict):
        return ["record from an older pipeline (lists no outputs)"]
    missing, changed = [], []
    for key, want in sorted(outputs.items()):
        path = _output_path(ctx, key)
        if path == out and not out.is_file():
            continue  # named already: "executed notebook … missing"
        state = _output_state(path, want if isinstance(want, dict) else {})
        if state == "missing":
            missing.append(str(path))
        elif state == "changed" and latest.get(key, name) == name:
            changed.append(str(path))
    reasons = []
    if missing:
        reasons.append(f"{'output missing:' if len(missing) == 1 else 'outputs missing:'} {shortlist(missing)}")
    if changed:
        reasons.append(f"{'output changed:' if len(changed) == 1 else 'outputs changed:'} {shortlist(changed)}")
    return reasons


def latest_claims(records: dict[str, dict | None]) -> dict[str, str]:
    """Output key → the stage whose record lists it and finished last."""
    best: dict[str, tuple[float, str]] = {}
    for name, record in records.items():
        outputs = record.get("outputs") if record else None
        if not isinstance(outputs, dict):
            continue
        finished = float(record.get("finished") or 0.0) if record else 0.0
        for key in outputs:
            if key not in best or finished >= best[key][0]:
                best[key] = (finished, name)
    return {key: name for key, (_, name) in best.items()}


def stage_outputs(ctx: Context, before: dict[str, tuple[int, int]], out: Path, since_ns: int | None = None,
                  claimed: frozenset[str] = frozenset(), own: frozenset[str] = frozenset(),
                  beside: list[tuple[int, int | None, frozenset[str]]] | None = None) -> dict[str, dict[str, Any]]:
    """The outputs of a stage that just succeeded, with their digests.

    Args:
      ctx: the run's directories.
      before: :func:`snapshot` taken before the stage ran.
      out: the executed notebook.
      since_ns: when an earlier attempt of the stage started that did not finish: files changed since then
        count too (its shards, its checkpoints), unless another stage's record lists them.
      claimed: output keys other stages' records list.
      own: output keys this stage's earlier record listed.
      beside: (start, end or None, the outputs their earlier records listed) of the stages that ran beside
        it in this run (:class:`cmtouch.pipeline.schedule.Windows`). A file that changed while one of them
        ran, that its record listed and this stage's did not, is its, not this stage's; any other changed
        file is listed by every stage that ran while it changed (a rerun too many, never a stale cache).

    Returns:
      Output key → digest.
    """
    after = snapshot(ctx)
    keys = {k for k, v in after.items() if before.get(k) != v}
    if since_ns is not None:
        keys |= {k for k, (_, mtime) in after.items() if mtime >= since_ns - _MTIME_SLACK_NS and k not in claimed}
    keys.add(f"runs/{os.path.relpath(out, ctx.runs_dir)}")
    found = {}
    for key in sorted(keys):
        try:
            digest = _digest(_output_path(ctx, key))
        except FileNotFoundError:
            continue  # removed again by the stage itself
        if key not in own and _theirs(key, digest["mtime_ns"], beside or []):
            continue
        found[key] = digest
    return found


def _theirs(key: str, mtime_ns: int, beside: list[tuple[int, int | None, frozenset[str]]]) -> bool:
    """Whether a stage that ran beside, and whose earlier record lists ``key``, ran when it changed."""
    return any(key in listed and start - _MTIME_SLACK_NS <= mtime_ns <= (end or mtime_ns) + _MTIME_SLACK_NS
               for start, end, listed in beside)

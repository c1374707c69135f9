"""Planning a run: for every stage, cached or would run and why, without starting a kernel or writing."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cmtouch.pipeline.keys import components_key, read_record, record_reasons, stage_components
from cmtouch.pipeline.notebook import notebook_parameters
from cmtouch.pipeline.outputs import latest_claims, output_reasons
from cmtouch.pipeline.stage import Context, Stage
from cmtouch.source import library_digest, library_files, stage_library_files


@dataclass
class StagePlan:
    """What :func:`plan` decided for one stage.

    Attributes:
      stage: the stage, with the injected parameters.
      key: its content key.
      components: the key's parts (``notebook``, ``parameters``, ``library``
        hashes, ``upstream`` name → key, ``preset``, ``format``).
      cached: its record matches and its executed notebook exists.
      reasons: why it would run (empty when cached).
      out: the executed notebook's path.
      record: the stage record's path.
      library_files: per-file hashes of the part of the library the stage depends on
        (:func:`cmtouch.source.stage_library_files`).
      claimed: output keys that other stages' records list (not this stage's to claim by time alone).
      listed: output key → its digest (sha256, or link target) in this stage's record, however old.
    """

    stage: Stage
    key: str
    components: dict[str, Any]
    cached: bool
    reasons: list[str]
    out: Path
    record: Path
    library_files: dict[str, str] = field(default_factory=dict, repr=False)
    claimed: frozenset[str] = field(default_factory=frozenset, repr=False)
    listed: dict[str, str] = field(default_factory=dict, repr=False)

    @property
    def marker(self) -> Path:
        """``.stages/<name>.running``: written when a run of the stage starts, removed when it succeeds."""
        return self.record.with_suffix(".running")

    @property
    def status(self) -> str:
        return "cached" if self.cached else "would run: " + "; ".join(self.reasons)


def listed_outputs(record: dict | None) -> dict[str, str]:
    """Output key → digest (sha256, or link target) of the outputs ``record`` lists."""
    outputs = record.get("outputs") if record else None
    if not isinstance(outputs, dict):
        return {}
    return {key: str(d.get("sha256", d.get("link", ""))) if isinstance(d, dict) else "" for key, d in outputs.items()}


def injected_parameters(ctx: Context) -> dict[str, str]:
    """What the pipeline passes every notebook that declares it (see :data:`cmtouch.pipeline.preset.INJECTED`)."""
    return {"preset": ctx.preset, "artifacts_dir": str(ctx.artifacts_dir), "out_dir": str(ctx.figures_dir)}


def plan(ctx: Context, stages: list[Stage], force: bool = False) -> list[StagePlan]:
    """Decides, for every stage, cached or would run and why; starts no kernel, writes nothing."""
    files = library_files()
    parts: dict[str, dict[str, str]] = {}  # notebook → the part of the library its stages depend on
    keys: dict[str, str] = {}
    out_plans = []
    read = {stage.name: read_record(ctx.records / f"{stage.name}.json") for stage in stages}
    latest = latest_claims({name: record for name, (record, _) in read.items()})
    for stage in stages:
        declared = notebook_parameters(ctx.notebooks / stage.notebook)
        params = {**stage.parameters, **{k: v for k, v in injected_parameters(ctx).items() if k in declared}}
        full = Stage(stage.name, stage.notebook, params, stage.needs)
        if stage.notebook not in parts:
            parts[stage.notebook] = stage_library_files(ctx.notebooks / stage.notebook, files)
        stage_files = parts[stage.notebook]
        components = stage_components(full, ctx.preset, ctx.notebooks, keys, library_digest(stage_files))
        key = components_key(components)
        keys[stage.name] = key
        out = ctx.runs_dir / f"{stage.name}.ipynb"
        record_path = ctx.records / f"{stage.name}.json"
        record, problem = read[stage.name]
        unfinished = record_path.with_suffix(".running").is_file()
        reasons = record_reasons(record, problem, components, key, out, stage_files, params, unfinished)
        if record is not None and not problem:
            reasons += output_reasons(ctx, stage.name, record, latest, out)
        if force:
            reasons = ["forced (--force)"] + reasons
        claimed = frozenset(k for k, owner in latest.items() if owner != stage.name)
        out_plans.append(StagePlan(full, key, components, not reasons, reasons, out, record_path, stage_files, claimed,
                                   listed_outputs(record)))
    return out_plans

"""The ``cmtouch`` command line: one subcommand per pipeline stage.

Each subcommand lives in the module that owns the stage and exposes
``main(argv: list[str]) -> int``; this file only dispatches, so importing it
stays cheap (no torch or MuJoCo until a subcommand needs them).
"""

from __future__ import annotations

import importlib
import sys

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("cmtouch.collect.cli", "collect episodes into official-schema TFRecords"),
    "inspect": ("cmtouch.data.inspect", "validate and summarise TFRecord files"),
    "pretrain": ("cmtouch.train.cli", "pretrain a touch encoder with a cross-modal objective"),
    "fewshot": ("cmtouch.report.fewshot_cli", "run one few-shot experiment"),
}


def _usage() -> str:
    lines = ["usage: cmtouch <command> [options]", "", "commands:"]
    lines += [f"  {name:<10} {help_}" for name, (_, help_) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Dispatches ``cmtouch <command> ...`` to the stage's ``main``.

    Args:
      argv: arguments after the program name (defaults to ``sys.argv[1:]``).

    Returns:
      The process exit status.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in {"-h", "--help"}:
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"cmtouch: unknown command {name!r}; valid: {', '.join(SUBCOMMANDS)}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    try:
        return int(module.main(rest) or 0)
    except OSError as e:  # a full disk or a read-only directory that a subcommand did not name itself
        from cmtouch.files import os_error_line

        print(f"cmtouch {name}: error: {os_error_line(e)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

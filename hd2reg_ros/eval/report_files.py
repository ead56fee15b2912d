"""The measure-or-render tail the benchmark scripts share: ``--json`` keeps every row of a run, ``--from-json``
renders the page again without measuring, ``--md`` writes the page with the command that made it."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any, Callable


def add_report_arguments(parser: argparse.ArgumentParser, page: str) -> None:
    """``--json``, ``--md`` (e.g. ``page``) and ``--from-json``."""
    parser.add_argument("--json", default="", help="write every row here")
    parser.add_argument("--md", default="", help=f"write the table here, e.g. {page}")
    parser.add_argument("--from-json", default="", help="render --md from this --json instead of measuring")


def measure_or_load(args: argparse.Namespace, run: Callable[[argparse.Namespace], dict]) -> dict:
    """The run's rows: measured by ``run(args)`` (and written to ``--json``), or read from ``--from-json``."""
    if args.from_json:
        return json.loads(Path(args.from_json).read_text())
    out = run(args)
    out["measured_by"] = _invocation()  # a page rendered later from the JSON names the measuring command
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))
    return out


def _invocation() -> str:
    return shlex.join(["python", sys.argv[0], *sys.argv[1:]])


def write_page(args: argparse.Namespace, script: str, render: Callable[[str], str],
               measured: dict | None = None) -> None:
    """``--md``: ``render(command)``, the command being this script's invocation (shell-quoted); for a page
    rendered ``--from-json``, the command that measured ``measured`` (its ``measured_by``) and then this one."""
    if args.md:
        command = shlex.join(["python", script, *sys.argv[1:]])
        if args.from_json and measured and measured.get("measured_by"):
            command = f"{measured['measured_by']}`, page rendered by `{command}"
        Path(args.md).write_text(render(command))


def read_json(path: str) -> Any:
    """A --json file, or None for an empty path."""
    return json.loads(Path(path).read_text()) if path else None

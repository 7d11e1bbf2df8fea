"""Training manifests made fit to commit: their ``command`` without this machine's paths.

    .venv/bin/python analysis/portable_manifests.py --to docs/results/original-copilots \
        runs/original/*.json

A manifest records the command that wrote it as ``sys.argv``, whose program path names the
machine's folders (``/home/x/.venv/bin/study-server``, or ``.../study_server/cli.py`` under
``python -m``). Each given manifest is written to ``--to`` (or over itself without it) with that
one field as ``provenance.portable_command`` gives it; every other field is kept as it is.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from study_server.copilot.checkpoint import atomic_write_json
from study_server.provenance import portable_command


def portable(manifest: dict) -> dict:
    if isinstance(manifest.get("command"), list):
        return {**manifest, "command": portable_command(manifest["command"])}
    return manifest


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("manifests", nargs="+", type=Path)
    ap.add_argument("--to", type=Path, default=None, help="folder to write them to")
    args = ap.parse_args(argv)
    if args.to is not None:
        args.to.mkdir(parents=True, exist_ok=True)
    for path in args.manifests:
        out = (args.to / path.name) if args.to is not None else path
        atomic_write_json(out, portable(json.loads(path.read_text())))


if __name__ == "__main__":
    main()

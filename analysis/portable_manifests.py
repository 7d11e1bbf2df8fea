"""Training manifests made fit to commit: their ``command`` without this machine's paths, and
(``--with-checkpoints``) the weights beside them, checked against the sha256 they record.

    .venv/bin/python analysis/portable_manifests.py --with-checkpoints \
        --to docs/results/original-copilots runs/original/*.json

A manifest records the command that wrote it as ``sys.argv``, whose program path names the
machine's folders (``/home/x/.venv/bin/study-server``, or ``.../study_server/cli.py`` under
``python -m``). Each given manifest is written to ``--to`` (or over itself without it) with that
one field as ``provenance.portable_command`` gives it; every other field is kept as it is.

With ``--with-checkpoints`` each manifest's checkpoint (``x.pt`` beside ``x.json``) is copied to
``--to`` too, after its sha256 is checked against the manifest's ``checkpoint_sha256``. A sweep
whose ``--out`` holds such a pair finds that training finished (its key and its checkpoint's
hash), so a sweep that spans machines goes on from the committed folder:
``cp docs/results/original-copilots/*.pt docs/results/original-copilots/*-*.json runs/original/``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from study_server.copilot.checkpoint import atomic_write_json
from study_server.provenance import atomic_write_bytes, portable_command, sha256_bytes


def portable(manifest: dict) -> dict:
    if isinstance(manifest.get("command"), list):
        return {**manifest, "command": portable_command(manifest["command"])}
    return manifest


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("manifests", nargs="+", type=Path)
    ap.add_argument("--to", type=Path, default=None, help="folder to write them to")
    ap.add_argument(
        "--with-checkpoints", action="store_true",
        help="copy each manifest's checkpoint (x.pt beside x.json) too, checked by its sha256",
    )  # fmt: skip
    args = ap.parse_args(argv)
    if args.with_checkpoints and args.to is None:
        ap.error("--with-checkpoints needs --to")
    if args.to is not None:
        args.to.mkdir(parents=True, exist_ok=True)
    for path in args.manifests:
        manifest = json.loads(path.read_text())
        if args.with_checkpoints:
            checkpoint = path.with_suffix(".pt")
            data = checkpoint.read_bytes() if checkpoint.is_file() else b""
            if sha256_bytes(data) != manifest.get("checkpoint_sha256"):
                raise SystemExit(f"{checkpoint}: missing, or not the checkpoint {path} names")
            atomic_write_bytes(args.to / checkpoint.name, data)
        out = (args.to / path.name) if args.to is not None else path
        atomic_write_json(out, portable(manifest))


if __name__ == "__main__":
    main()

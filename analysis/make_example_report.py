"""Regenerate docs/example-report/: bot participants -> `study-server analyze` -> report.

    .venv/bin/python analysis/make_example_report.py [--out docs/example-report]

Runs scripted participants (Laggy and Noisy pilots, alternating, one seed each) through a copy
of protocols/smoke.toml with longer blocks (EXAMPLE below; the bots' folder is a temporary
directory, never participants/), then the same `analyze` an analyst runs, and one `replay --png`
filmstrip. The copilots are the repository's trained checkpoints when both exist, else untrained
networks (the report then says nothing about skill, only shows the pipeline).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

from study_server.evaluation.replay import ReplayConfig
from study_server.evaluation.report import AnalyzeConfig, analyze
from study_server.evaluation.synthetic import REPO, full_pilot_checkpoint, protocol_root, run_bots

# smoke.toml's shape with blocks long enough to land: practice 5, 15 episodes per copilot, the
# study's 500-step cap. About 30 s per bot on a 2-core machine.
EXAMPLE = {"practice_episodes": 5, "block_episodes": 15, "max_steps": 500}
# Orders alternate AB, BA, ... with creation; this pilot sequence gives each pilot both orders
# (alternating pilots too would tie every Laggy bot to one order and confound pilot with order).
PILOTS = [("laggy", 0), ("noisy", 1), ("noisy", 2), ("laggy", 3), ("laggy", 4), ("noisy", 5)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "example-report")
    ap.add_argument("--bots", type=int, default=len(PILOTS), help="how many bots (<= 6)")
    ap.add_argument("--keep", type=Path, help="keep the bots' data here (reused if it exists)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="example-report-") as tmp:
        root = args.keep or Path(tmp)
        protocol = protocol_root(root / "repo", **EXAMPLE)
        data = root / "participants"
        if not data.exists():
            for r in run_bots(protocol, data, PILOTS[: args.bots], full_pilot_checkpoint(root)):
                print(r.summary(), flush=True)
        if args.out.exists():
            shutil.rmtree(args.out)
        report = analyze(AnalyzeConfig(out=args.out, data=data))
        shutil.copyfile(protocol, args.out / "protocol.toml")
        strip = args.out / "figures" / "replay_P002_episode6.png"
        ReplayConfig(participant="P002", data=data, episode="6", png=True, out=strip).run()
        # The data folder is temporary: name it by its role, not its random path, in the report;
        # and show what `replay --png` gives (not part of `analyze`'s output).
        text = report.read_text().replace(str(data), "<bots' data folder>")
        text += (
            "\n## Replay (added by analysis/make_example_report.py)\n\n"
            "`study-server replay P002 --episode 6 --png` (the first copilot episode of P002):\n\n"
            f"![replay](figures/{strip.name})\n\n"
            f"The bots ran `protocol.toml` (smoke.toml with {EXAMPLE}); pilots and seeds: "
            + ", ".join(f"{p} {s}" for p, s in PILOTS[: args.bots])
            + ".\n"
        )
        report.write_text(text)
    print(report)


if __name__ == "__main__":
    main()

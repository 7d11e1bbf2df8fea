"""The `study-server` command: one tyro subcommand per config dataclass.

Each command is a dataclass (a docstring per field becomes its --help) with a ``run()`` method.
Add a command by adding one line to ``COMMANDS``.
"""

from __future__ import annotations

import importlib
import sys

import tyro

from study_server.provenance import startup_git_version

# Each command's config class, by module and name: a command loads only its own module (and what
# that imports). Importing them all, as the listing of every command needs, loads torch, scipy
# and matplotlib: about 5 s of CPU before a participant code is printed or a protocol error said.
COMMANDS: dict[str, tuple[str, str]] = {
    "analyze": ("study_server.evaluation.report", "AnalyzeConfig"),
    "replay": ("study_server.evaluation.replay", "ReplayConfig"),
    "bench": ("study_server.bench", "BenchConfig"),
    "train-pilot": ("study_server.copilot.train_pilot", "TrainPilotConfig"),
    "pretrain": ("study_server.copilot.train", "PretrainConfig"),
    "simulate": ("study_server.copilot.simulate", "SimulateConfig"),
    "sweep": ("study_server.copilot.sweep", "SweepConfig"),
    "participant": ("study_server.experimenter.commands", "ParticipantCommand"),
    "export": ("study_server.experimenter.commands", "ExportConfig"),
    "verify": ("study_server.experimenter.verify", "VerifyConfig"),
    "bot": ("study_server.experimenter.bot", "BotConfig"),
    "gridworld": ("study_server.gridworld.experiment", "GridworldConfig"),
    "pendulum": ("study_server.pendulum.landscape", "PendulumConfig"),
    "serve": ("study_server.web.serve", "ServeConfig"),
    "lock": ("study_server.experimenter.lock", "LockConfig"),
    "dry-run": ("study_server.experimenter.dry_run", "DryRunConfig"),
    "deploy-nginx": ("study_server.serving.nginx", "DeployNginx"),
    "front": ("study_server.serving.front", "FrontConfig"),
    "drain": ("study_server.serving.drain", "DrainConfig"),
    "status": ("study_server.serving.study_status", "StatusConfig"),
    "monitor": ("study_server.serving.monitor_all", "MonitorConfig"),
    "prolific": ("study_server.platform.command", "ProlificConfig"),
}


def command_class(name: str) -> type:
    """The config class of command ``name``."""
    module, cls = COMMANDS[name]
    return getattr(importlib.import_module(module), cls)


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    # Pin the code version now: a training that runs for an hour must not record the commit
    # that HEAD has moved to by the time it writes its manifest.
    startup_git_version()
    # The help and its errors name the command as the README does, not the path that started
    # it (`python -m study_server.cli` put this checkout's path in every usage line).
    if args and args[0] in COMMANDS:  # one command: only its module is loaded
        config = tyro.cli(command_class(args[0]), prog=f"study-server {args[0]}", args=args[1:])
    else:  # the listing of every command (no command, --help, a mistyped one)
        commands = {name: command_class(name) for name in COMMANDS}
        config = tyro.extras.subcommand_cli_from_dict(commands, prog="study-server", args=args)
    config.run()


if __name__ == "__main__":
    main()

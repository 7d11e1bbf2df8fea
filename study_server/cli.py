"""The `study-server` command: one tyro subcommand per config dataclass.

Each command is a dataclass (a docstring per field becomes its --help) with a ``run()`` method.
Add a command by adding one line to ``_commands()``.
"""

from __future__ import annotations

import tyro

from study_server.provenance import startup_git_version


def _commands() -> dict[str, type]:
    # Imported here so `study-server --help` stays the only place that loads every command.
    from study_server.bench import BenchConfig
    from study_server.copilot.simulate import SimulateConfig
    from study_server.copilot.sweep import SweepConfig
    from study_server.copilot.train import PretrainConfig
    from study_server.copilot.train_pilot import TrainPilotConfig
    from study_server.evaluation.replay import ReplayConfig
    from study_server.evaluation.report import AnalyzeConfig
    from study_server.experimenter.bot import BotConfig
    from study_server.experimenter.commands import ExportConfig, ParticipantCommand
    from study_server.experimenter.dry_run import DryRunConfig
    from study_server.experimenter.lock import LockConfig
    from study_server.experimenter.verify import VerifyConfig
    from study_server.gridworld.experiment import GridworldConfig
    from study_server.pendulum.landscape import PendulumConfig
    from study_server.platform.command import ProlificConfig
    from study_server.serving.drain import DrainConfig
    from study_server.serving.front import FrontConfig
    from study_server.serving.nginx import DeployNginx
    from study_server.serving.study_status import StatusConfig
    from study_server.web.serve import ServeConfig

    return {
        "analyze": AnalyzeConfig,
        "replay": ReplayConfig,
        "bench": BenchConfig,
        "train-pilot": TrainPilotConfig,
        "pretrain": PretrainConfig,
        "simulate": SimulateConfig,
        "sweep": SweepConfig,
        "participant": ParticipantCommand,
        "export": ExportConfig,
        "verify": VerifyConfig,
        "bot": BotConfig,
        "gridworld": GridworldConfig,
        "pendulum": PendulumConfig,
        "serve": ServeConfig,
        "lock": LockConfig,
        "dry-run": DryRunConfig,
        "deploy-nginx": DeployNginx,
        "front": FrontConfig,
        "drain": DrainConfig,
        "status": StatusConfig,
        "prolific": ProlificConfig,
    }


def main() -> None:
    # Pin the code version now: a training that runs for an hour must not record the commit
    # that HEAD has moved to by the time it writes its manifest.
    startup_git_version()
    # The help and its errors name the command as the README does, not the path that started
    # it (`python -m study_server.cli` put this checkout's path in every usage line).
    config = tyro.extras.subcommand_cli_from_dict(_commands(), prog="study-server")
    config.run()


if __name__ == "__main__":
    main()

"""The `study-server` command: one tyro subcommand per config dataclass.

Each command is a dataclass (a docstring per field becomes its --help) with a ``run()`` method.
Add a command by adding one line to ``_commands()``.
"""

from __future__ import annotations

import tyro


def _commands() -> dict[str, type]:
    # Imported here so `study-server --help` stays the only place that loads every command.
    from study_server.bench import BenchConfig

    return {
        "bench": BenchConfig,
    }


def main() -> None:
    config = tyro.extras.subcommand_cli_from_dict(_commands())
    config.run()


if __name__ == "__main__":
    main()

"""Subcommands whose modules are imported only when they are the one run.

A command's parser is declared with its name and help, so `teledemo --help` lists every
command without importing one; its module (arguments, description, run function) is
imported when argparse picks that command. `teledemo episode --help` thus loads the
episode tool alone, not MuJoCo, OpenCV or the benches.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
from collections.abc import Mapping


@dataclasses.dataclass(frozen=True)
class Command:
    """One subcommand, named by where its code is."""

    module: str
    """Dotted module path, imported when this command is picked."""
    help: str
    """One line for the parent's command list."""
    add_arguments: str = "add_arguments"
    """Name of the module's function that declares the arguments on a given parser."""
    run: str = "run"
    """Name of the module's function that takes the parsed arguments and returns the exit code."""


class _LazySubparsers(argparse._SubParsersAction):
    """Fills in the picked subcommand's parser from its module before it parses the rest."""

    commands: Mapping[str, Command] = {}
    run_dest = "run"

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        name = values[0]
        if name in self.commands:
            load(self._name_parser_map[name], self.commands[name], self.run_dest)
        super().__call__(parser, namespace, values, option_string)


def load(parser: argparse.ArgumentParser, command: Command, run_dest: str = "run") -> None:
    """Import the command's module and declare its arguments, its description (the
    module's docstring) and its run function (as `run_dest` in the parsed arguments)."""
    module = importlib.import_module(command.module)
    parser.description = (module.__doc__ or command.help).strip()
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    getattr(module, command.add_arguments)(parser)
    parser.set_defaults(**{run_dest: getattr(module, command.run)})


def add_commands(
    parser: argparse.ArgumentParser,
    commands: Mapping[str, Command],
    dest: str,
    metavar: str,
    run_dest: str = "run",
) -> argparse._SubParsersAction:
    """One subparser per command, each filled in only if it is picked; the picked one's
    name ends up in `args.<dest>`, its run function in `args.<run_dest>` (a command with
    commands of its own names another `run_dest` for them, keeping `run` its own)."""
    sub = parser.add_subparsers(dest=dest, required=True, metavar=metavar, action=_LazySubparsers)
    sub.commands = commands
    sub.run_dest = run_dest
    for name, command in commands.items():
        sub.add_parser(name, help=command.help)
    return sub


def add_rig_arguments(
    parser: argparse.ArgumentParser, positional: bool = False, default: str = "launch.yaml"
) -> None:
    """The launch file and `--set`, the same for every command that joins or reads a rig.
    `positional`: the file is the first argument (`teledemo launch FILE`), else `--config`."""
    names = ["config"] if positional else ["--config"]
    extra = {"nargs": "?"} if positional else {}
    parser.add_argument(
        *names, default=default, help="the rig's launch file (default: %(default)s)", **extra
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a launch.yaml key, e.g. --set input.device=gamepad (repeatable)",
    )

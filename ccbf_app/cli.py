"""The ``ccbf`` command line: one subcommand per module, imported only when it runs.

=========== ====================== ==========================================================
command     module                 what it does
=========== ====================== ==========================================================
``rollout`` :mod:`ccbf_app.rollout` the paper's nominal policy through the shield, summarised
``demo``    :mod:`ccbf_app.demo`    the paper's demo under every shield: figures, GIF, tables
``bench``   :mod:`ccbf_app.bench`   env steps per second, the split of a step, per shield and N
``train``   :mod:`ccbf_app.train`   PPO through the shield: stable-baselines3, or Ray RLlib
``eval``    :mod:`ccbf_app.evaluate` shields x policies x scenarios x seeds (``evaluation``)
=========== ====================== ==========================================================

Each module has ``add_arguments(parser)`` and ``command(args) -> int``. Only the subcommand
being run is imported (``ccbf --help`` loads none of them, so it answers at once).

Exit codes: 0 success, 2 usage or configuration error: one line on stderr naming the flag or
the field, ``ccbf SUBCOMMAND: error: ...`` (no help text, no traceback).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

COMMANDS: dict[str, tuple[str, str]] = {
    "rollout": ("ccbf_app.rollout", "run the constant-leader policy and summarise the episode"),
    "demo": ("ccbf_app.demo", "reproduce the paper's 3-agent demo under every shield"),
    "bench": ("ccbf_app.bench", "measure env and shield speed"),
    "train": ("ccbf_app.train", "train PPO through the safety shield: stable-baselines3 "
              "(default) or Ray RLlib (--backend rllib)"),
    "eval": ("ccbf_app.evaluate", "evaluate shields and policies over scenarios and seeds"),
}
"""Subcommand -> (module, one-line help)."""


class _Parser(argparse.ArgumentParser):
    """A usage error is one line (argparse's message names the flag) and exit code 2; the
    help is one ``--help`` away instead of printed above it."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def integer(minimum: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer >= ``minimum``, else a usage error naming the flag
    (``argument --seed: must be an integer >= 0, got -1``)."""

    def parse(text: str) -> int:
        refusal = argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}")
        try:
            value = int(text)
        except ValueError:
            raise refusal from None
        if value < minimum:
            raise refusal
        return value

    return parse


class _Version(argparse.Action):
    """``--version``: imports ``ccbf_env`` for its version only when asked."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        from ccbf_env import __version__

        print(f"ccbf-env {__version__}")
        parser.exit()


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``ccbf`` parser; the options of ``command`` (a key of :data:`COMMANDS`) are added by
    importing its module, the other subcommands are listed with their help only."""
    parser = _Parser(prog="ccbf", description="Formation control under a collaborative CBF "
                     "safety shield (Butler, Leung & Pare, arXiv:2311.11156).")
    parser.add_argument("--version", action=_Version, nargs=0, help="print the version")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, summary) in COMMANDS.items():
        sub = commands.add_parser(name, help=summary, description=summary)
        if name == command:
            importlib.import_module(module).add_arguments(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``ccbf``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((arg for arg in argv if not arg.startswith("-")), None)
    parser = build_parser(command if command in COMMANDS else None)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse exits on --help, --version and usage errors
        return int(exc.code or 0)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    from ccbf_env.errors import ConfigError, DependencyNotInstalled  # after --help: fast

    try:
        return int(importlib.import_module(COMMANDS[args.command][0]).command(args))
    except (ConfigError, DependencyNotInstalled) as exc:
        print(f"ccbf {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

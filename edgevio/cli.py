"""The `edgevio` command line: a thin shell over library functions.

Each verb lives in its own module under edgevio/commands/ and exposes a click command
named `command`; this file discovers them, and maps the error kinds of edgevio.errors to
the exit codes of the contract (0 ok, 1 check failed, 2 bad input) without tracebacks.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys

import click

import edgevio.commands
from edgevio.errors import CheckFailed, UserError


class EdgevioGroup(click.Group):
    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except UserError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)
        except CheckFailed as exc:
            click.echo(f"FAILED: {exc}", err=True)
            sys.exit(1)
        except KeyboardInterrupt:
            click.echo("interrupted", err=True)
            sys.exit(130)


@click.group(cls=EdgevioGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="edgevio")
def cli() -> None:
    """edgevio: PyTorch pose models to verified int8 firmware for STM32N6-class MCUs."""


def _register_commands() -> None:
    for mod in sorted(pkgutil.iter_modules(edgevio.commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"edgevio.commands.{mod.name}")
        cmd = getattr(module, "command", None)
        if isinstance(cmd, click.Command):
            cli.add_command(cmd)


_register_commands()


def main() -> None:
    cli(prog_name="edgevio")


if __name__ == "__main__":
    main()

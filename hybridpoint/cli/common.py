"""Shared CLI plumbing: lazy subcommands and the one-line error contract.

Commands raise :class:`hybridpoint.io.InputError` for bad input; ``run_cli`` prints
``<prog>: error: <message>`` on one line and exits 2 (click's own usage errors also
exit 2). Modules that define commands are imported only when the command runs, so
``hybrid-datagen --help`` stays fast and does not import torch.
"""

from __future__ import annotations

import importlib
import sys

import click

from ..io import InputError


class LazyGroup(click.Group):
    """A click group whose subcommands live in modules imported on first use.

    ``lazy_commands`` maps a command name to ``"package.module:attribute"``.
    """

    def __init__(self, *args, lazy_commands: dict[str, str] | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.lazy_commands = dict(lazy_commands or {})

    def list_commands(self, ctx):
        return sorted(set(super().list_commands(ctx)) | set(self.lazy_commands))

    def get_command(self, ctx, name):
        if name in self.lazy_commands:
            module, attr = self.lazy_commands[name].split(":")
            return getattr(importlib.import_module(module), attr)
        return super().get_command(ctx, name)


def run_cli(cmd: click.Command, prog: str, argv=None) -> None:
    """Run a click command; InputError -> one line on stderr and exit 2."""
    try:
        rv = cmd.main(args=argv, prog_name=prog, standalone_mode=False)
    except InputError as e:
        click.echo(f"{prog}: error: {e}", err=True)
        sys.exit(2)
    except click.exceptions.Abort:
        click.echo(f"{prog}: aborted", err=True)
        sys.exit(130)
    except click.ClickException as e:
        e.show()
        sys.exit(e.exit_code)
    except click.exceptions.Exit as e:
        sys.exit(e.exit_code)
    sys.exit(rv if isinstance(rv, int) else 0)


def parse_size(value: str, min_side: int = 2, option: str = "--size") -> tuple[int, int]:
    """ "320" -> (320, 320); "320x240" -> (320, 240) (width x height); InputError otherwise."""
    try:
        parts = [int(p) for p in str(value).lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or min(parts) < min_side:
        raise InputError(f"{option}: expected N or WxH in pixels with sides >= {min_side}, got {value!r}")
    return parts[0], parts[1]

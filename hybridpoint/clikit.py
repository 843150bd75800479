"""The CLI kit that every command uses (``hybrid-datagen``, ``hybrid-train``, ``hybrid-eval``,
``hybrid-match``, the pipelines): lazy subcommands, the one-line error contract, config
options. It stands on the ground floor (it imports only ``io``, ``config``, ``interrupt`` and click), so
``datagen/cli`` uses it without standing above the training CLIs.

Commands raise :class:`hybridpoint.io.InputError` for bad input; ``run_cli`` prints
``<prog>: error: <message>`` on one line and exits 2 (click's own usage errors also
exit 2), and so it does for an ``OSError`` (``<file>: <reason>``: a read-only output
folder, a full disk). SIGTERM and SIGINT stop a command by ``hybridpoint.interrupt.Interrupted``;
``run_cli`` prints ``<prog>: stopped by SIGTERM ...; resume with: <command>`` on one line
(rank 0 only under torchrun) and exits 143 (SIGTERM) or 130 (SIGINT). Modules that
define commands are imported only when the command runs, so ``hybrid-datagen --help``
stays fast and does not import torch.

Config options (``config_option``): an option that sets keys of the command's config
dataclass. Its click default is None, so the function sees None unless the user gave
it; ``given_flags(ctx)`` collects the given ones as the last layer of
``hybridpoint.config.resolve`` (defaults < --config < given flags), and ``--help``
shows the dataclass default, looked up only when help is shown (the dataclass is the
one home of the default; a CLI module need not import torch to show it).
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable
from typing import Any

import click
from click.core import ParameterSource

from . import interrupt
from .config import default_of, nested
from .io import InputError, os_error_line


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


def run_cli(cmd: click.Command, prog: str, argv=None, resume: str | None = None) -> None:
    """Run a click command; InputError -> one line on stderr and exit 2; SIGTERM / SIGINT ->
    the resume line and exit 143 / 130 (``resume``: the command that continues, when it is
    not the command line as typed; see ``hybridpoint.interrupt``)."""
    try:
        with interrupt.handling():
            rv = cmd.main(args=argv, prog_name=prog, standalone_mode=False)
    except interrupt.Interrupted as e:
        e.annotate(resume=resume or "")
        if interrupt.resume_line_wanted() and int(os.environ.get("RANK", "0") or 0) == 0:
            click.echo(e.line(prog), err=True)
        sys.exit(e.exit_code)
    except InputError as e:
        click.echo(f"{prog}: error: {e}", err=True)
        sys.exit(2)
    except OSError as e:  # an output that cannot be written (read-only folder, full disk): one line too
        click.echo(f"{prog}: error: {os_error_line(e)}", err=True)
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


def format_size(size) -> str:
    """(320, 320) -> "320", (320, 240) -> "320x240", () -> "native" (the inverse of ``parse_size``)."""
    size = tuple(size)
    if not size:
        return "native"
    return str(size[0]) if size[0] == size[1] else f"{size[0]}x{size[1]}"


def show_value(value) -> str | None:
    """A config default as --help shows it: lists comma-joined; nothing for "" or an empty list."""
    if isinstance(value, (list, tuple)):
        return ",".join(str(v) for v in value) or None
    return str(value) if value != "" else None


class ConfigOption(click.Option):
    """An option for keys of a config dataclass; see ``config_option``."""

    def __init__(self, *args, config: type | str, key: str, to_config=None, show=None, **kwargs):
        kwargs["default"] = None
        super().__init__(*args, **kwargs)
        self.config, self.key = config, key
        self.to_config: Callable[[Any], dict] = to_config or (lambda v: {key: v})
        self.custom_show = show

    def config_class(self) -> type:
        if isinstance(self.config, str):
            module, name = self.config.split(":")
            self.config = getattr(importlib.import_module(module), name)
        return self.config

    def get_help_extra(self, ctx):  # click >= 8.2: the "[default: ...]" of the help line
        extra = super().get_help_extra(ctx)
        if self.required:
            return extra
        value = default_of(self.config_class(), self.key)
        if self.custom_show is not None:
            text = self.custom_show(value)
        elif self.is_bool_flag:  # the name of the default side of --a/--b; nothing for a lone flag
            text = (self.opts if value else self.secondary_opts)[0].lstrip("-") if self.secondary_opts else None
        else:
            text = show_value(value)
        if text:
            extra["default"] = text
        return extra


def config_option(*decls, config: type | str, key: str, to_config=None, show=None, **kwargs):
    """``click.option`` for key ``key`` (dotted) of config dataclass ``config`` (the class,
    or "module:Class", imported only for --help).

    ``to_config(value) -> {dotted key: value}`` turns the parsed value into config keys
    (default ``{key: value}``); ``show(default) -> str`` formats the default for --help
    (default: lists comma-joined; None shows nothing). Boolean flags show their name.
    """
    return click.option(*decls, cls=ConfigOption, config=config, key=key, to_config=to_config, show=show, **kwargs)


def given_flags(ctx: click.Context | None = None, **plain: str) -> dict:
    """The config options the user gave (command line or environment), as a nested dict
    of config keys: the last layer of ``hybridpoint.config.resolve``. ``plain`` maps the
    names of plain click options to config keys, for options not declared with
    ``config_option``."""
    ctx = ctx or click.get_current_context()
    flat: dict = {}
    for param in ctx.command.params:
        name = param.name
        if ctx.get_parameter_source(name) in (None, ParameterSource.DEFAULT, ParameterSource.DEFAULT_MAP):
            continue
        if isinstance(param, ConfigOption):
            flat.update(param.to_config(ctx.params[name]))
        elif name in plain:
            flat[plain[name]] = ctx.params[name]
    return nested(flat)

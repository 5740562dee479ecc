"""The ``handpipe`` command line: ``ingest``, ``fit``, ``report`` (+ ``simulate``, ``hands``, ``catalog``).

Commands only parse options, call stages through the runner and print; every
``HandpipeError`` becomes one line on stderr and exit code 1.
"""
from __future__ import annotations

import errno
import gc
import importlib
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Optional, get_args, get_origin

import typer
import typer.completion
from typer import _click as click  # typer >= 0.29 ships its own copy of click; its commands are built on it
from typer._click.exceptions import ClickException
from typer._click.globals import get_current_context
from typer._click.utils import make_default_short_help
from typer._coercion import RuntimeParam, build_runtime_param, resolve_type_descriptor
from typer._param_types import coerce_cli_path
from typer.core import TyperGroup, TyperOption
from typer.models import OptionInfo

from handpipe.schemas import SchemaError

from . import commands, executors, interrupts, options, ui
from . import config as config_mod
from .errors import HandpipeError, cli_message

# The command tree is lazy: the groups list their commands from one table (pipeline/commands.py) and a
# command's module is imported only when that command runs or shows its --help. Building the whole tree
# (every module, typer's parameter machinery for ~200 options) cost more than the start-up budget
# (bench/bench_startup.py). The root's own options are plain click options: typer coerces its parameters
# through pydantic, which would be imported before any sub-command even when it only prints help.
CONTEXT = {"help_option_names": ["-h", "--help"]}


def _typer_app(**kw) -> typer.Typer:
    # plain help text (typer's rich help formatter alone costs more than the start-up budget)
    return typer.Typer(rich_markup_mode=None, pretty_exceptions_enable=False, **kw)


def _function(row: commands.Command):
    return getattr(importlib.import_module(f"handpipe.pipeline.{row.module}"), row.attr)


def _build(path: tuple[str, ...]) -> click.Command:
    """The real command (or group) of one table row, built by typer from its module."""
    row = commands.COMMANDS[path]
    holder = _typer_app()
    holder.callback()(lambda: None)   # always a group, so typer does not collapse a single command
    name = path[-1]
    if row.app:
        holder.add_typer(_function(row), name=name, short_help=row.help)
    elif row.callback:
        fn = _function(row)
        sub = _typer_app()
        sub.callback(invoke_without_command=True, help=fn.__doc__, short_help=row.help)(fn)
        for child in commands.children(path):
            sub.command(child, short_help=commands.COMMANDS[path + (child,)].help)(
                _function(commands.COMMANDS[path + (child,)]))
        holder.add_typer(sub, name=name)
    else:
        holder.command(name, short_help=row.help)(_function(row))
    cmd = typer.main.get_command(holder).commands[name]
    _plain_coercion(cmd)
    return cmd


@dataclass(frozen=True)
class _PlainRuntimeParam(RuntimeParam):
    """Typer's conversion of a command-line value, for the annotations handpipe's commands use (str, Path, lists
    of them, and the numbers of ``options.number``, whose parser keeps the text), without pydantic: typer
    converts every value through a pydantic TypeAdapter, and importing pydantic and building the adapters cost
    0.06-0.08 s of every command (``ingest glove``: 1.3 s in all).  Anything else (a bool from the study config,
    a number, an unknown annotation) goes to typer's own conversion, which then imports pydantic."""

    def _coerce_value(self, value, param, ctx):
        try:
            if self.parameter_info.parser is not None:
                return self.parameter_info.parser(value)
            if isinstance(value, (list, tuple)) and get_origin(self.annotation) is list:
                item = get_args(self.annotation)[0]
                if all(isinstance(v, str) for v in value):
                    return [self._leaf(item, v, param, ctx) for v in value]
            elif isinstance(value, str):
                return self._leaf(self.annotation, value, param, ctx)
        except _Fallback:
            pass
        return build_runtime_param(param.type_descriptor)._coerce_value(value, param=param, ctx=ctx)

    def _leaf(self, annotation, value: str, param, ctx):
        if annotation is str:
            return value
        if annotation is Path and self.parameter_info.path_type in (None, Path):
            # what pydantic makes of the text, then typer's own checks (exists=, dir_okay=, resolve_path=, ...)
            return coerce_cli_path(Path(value), self.parameter_info, path_type=Path, param=param, ctx=ctx)
        raise _Fallback


class _Fallback(Exception):
    pass


def _plain_coercion(cmd: click.Command) -> None:
    """Give every str / Path / list / bool / ``options.number`` parameter of a built command (its --help too,
    which click makes on first use: made here, with the root's help names) the plain conversion."""
    params = list(getattr(cmd, "params", ()))
    if getattr(cmd, "add_help_option", False):
        params.append(cmd.get_help_option(SimpleNamespace(help_option_names=CONTEXT["help_option_names"])))
    for p in params:
        td = getattr(p, "type_descriptor", None)
        if td is None or td.file_annotation is not None or getattr(p, "_runtime_param", 0) is not None:
            continue
        leaf = get_args(td.annotation)[0] if get_origin(td.annotation) is list else td.annotation
        # bool: flags give bools, which typer passes through, and an absent one None (no conversion either)
        if td.parameter_info.parser is not None or leaf in (str, Path, bool):
            p._runtime_param = _PlainRuntimeParam(annotation=td.annotation, parameter_info=td.parameter_info)
    for sub in getattr(cmd, "commands", {}).values():
        _plain_coercion(sub)


class _LazyCommands(Mapping):
    """name → command of one group; a command is built (its module imported) on first access."""

    def __init__(self, path: tuple[str, ...]) -> None:
        self.path, self._built = path, {}

    def __iter__(self):
        return iter(commands.children(self.path))

    def __len__(self) -> int:
        return len(commands.children(self.path))

    def __getitem__(self, name: str) -> click.Command:
        if name not in self._built:
            child = self.path + (name,)
            row = commands.COMMANDS.get(child)
            if row is None or len(child) != len(self.path) + 1:
                raise KeyError(name)
            self._built[name] = LazyGroup(child, row.help) if isinstance(row, commands.Group) else _build(child)
        return self._built[name]


class LazyGroup(TyperGroup):
    """A group whose listing, help and completion come from the command table, importing nothing."""

    def __init__(self, path: tuple[str, ...], help: str, **attrs) -> None:
        super().__init__(name=path[-1] if path else "handpipe", help=help, rich_markup_mode=None,
                         no_args_is_help=True, **attrs)
        self.path = path
        self.commands = _LazyCommands(path)

    def get_help_option(self, ctx: click.Context) -> click.Parameter | None:
        # typer's own help option is coerced through pydantic (see _PlainOption)
        names = self.get_help_option_names(ctx)
        if not names or not self.add_help_option:
            return None
        if self._help_option is None:
            self._help_option = _PlainOption(names, bool, is_flag=True, is_eager=True, expose_value=False,
                                             callback=_show_help, help="Show this message and exit.")
        return self._help_option

    def _rows(self) -> list[tuple[str, str]]:
        return [(n, commands.COMMANDS[self.path + (n,)].help) for n in commands.children(self.path)]

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        rows = self._rows()
        if rows:
            limit = formatter.width - 6 - max(len(n) for n, _ in rows)
            with formatter.section("Commands"):
                formatter.write_dl([(n, make_default_short_help(h, limit)) for n, h in rows])

    def shell_complete(self, ctx: click.Context, incomplete: str):
        from typer._click.shell_completion import CompletionItem

        items = [CompletionItem(n, help=h) for n, h in self._rows() if n.startswith(incomplete)]
        return items + click.Command.shell_complete(self, ctx, incomplete)


def _main(quiet: bool, verbose: bool, config: Optional[str], wait: float) -> None:
    ctx = get_current_context()
    ui.set_level(quiet, verbose)
    from . import runner

    runner.LOCK_WAIT = wait
    cfg_path = config_mod.find_config(Path(config) if config else None)
    cfg = config_mod.apply_runner_section(config_mod.load_config(cfg_path), cfg_path)
    if cfg:
        ui.detail(f"config: {cfg_path}")
        ctx.default_map = {**(ctx.default_map or {}), **config_mod.to_default_map(cfg, ctx.command, ctx, cfg_path)}
    ctx.obj = {"config_path": cfg_path, "config": cfg}


class _PlainOption(TyperOption):
    """A root option converted by a plain function. Typer coerces its parameters through pydantic, whose
    import (several times typer's own) would come before every sub-command, even one asked for --help."""

    def __init__(self, decls: list[str], annotation: type, **kw) -> None:
        super().__init__(param_decls=decls, type_descriptor=resolve_type_descriptor(annotation, OptionInfo()), **kw)
        self._convert = annotation

    def process_value(self, ctx: click.Context, value):
        if value is None:
            return self.callback(ctx, self, None) if self.callback is not None else None
        try:
            value = self._convert(value)
        except ValueError:
            noun = {float: "a number", int: "an integer"}.get(self._convert, f"a {self._convert.__name__}")
            raise options.OptionError(f"{self.opts[0]}: expected {noun}, found {value!r}") from None
        return self.callback(ctx, self, value) if self.callback is not None else value


def _show_help(ctx: click.Context, param: click.Parameter, value: bool | None) -> None:
    if value and not ctx.resilient_parsing:
        click.echo(ctx.get_help(), color=ctx.color)
        ctx.exit()


def root_command() -> LazyGroup:
    """The ``handpipe`` command (a click group); walking it with ``get_command`` builds the whole tree."""
    if os.environ.get("_HANDPIPE_COMPLETE"):   # a shell asks for completions: typer's shell classes
        from typer.completion import completion_init

        completion_init()
    return LazyGroup((), commands.ROOT_HELP, callback=_main, context_settings=CONTEXT, params=[
        _PlainOption(["--install-completion"], bool, is_flag=True, expose_value=False,
                     callback=typer.completion.install_callback, help="Install completion for the current shell."),
        _PlainOption(["--show-completion"], bool, is_flag=True, expose_value=False,
                     callback=typer.completion.show_callback,
                     help="Show completion for the current shell, to copy it or customize the installation."),
        _PlainOption(["--quiet", "-q"], bool, is_flag=True, default=False, help="Only print errors and final results."),
        _PlainOption(["--verbose", "-v"], bool, is_flag=True, default=False, help="Print details of every step."),
        _PlainOption(["--config"], str, metavar="PATH",
                     help="Study config (TOML); default: ./handpipe.toml if present. Flags override it."),
        _PlainOption(["--wait"], float, default=10.0, show_default=True, metavar="SECONDS", callback=options.WAIT_SECONDS.check,
                     help="Seconds a writing command waits for another writer of the same dataset before "
                          f"stopping (writing nothing); a writing command's own --wait overrides it [{options.WAIT_SECONDS.text()}]."),
    ])


def _print_error(e: Exception | str) -> None:
    # one line; the console interprets no markup or emoji codes in paths/file contents
    msg = cli_message(e) if isinstance(e, Exception) else " ".join(e.split())  # the parameters it names shown as flags
    ui.console.print("error:", style="red", end=" ")
    ui.console.print(msg, highlight=False, soft_wrap=True)


def _interrupted() -> int:
    from . import runner, snapshot

    ds = runner.ACTIVE.get("dataset")
    if ds is None:
        ui.console.print("interrupted; nothing was written")
    else:
        now = snapshot.current_id(ds)
        if now == (runner.ACTIVE.get("before") or None):
            ui.console.print(f"interrupted; {ds} unchanged")
        else:
            ui.console.print(f"interrupted after the commit; {ds} holds the new snapshot {now}")
    # A KeyboardInterrupt that passed through an exec() of source text on its way here (dataclasses and
    # namedtuples build their methods so, e.g. in a module being imported at Ctrl-C) leaves CPython's
    # "unhandled KeyboardInterrupt" flag set although it was handled: the interpreter then kills itself with
    # SIGINT at exit (status -2, not 130).  Every exec() of source text that completes clears the flag.
    exec("None")  # noqa: S102
    interrupts.clear()
    return 130


# OpenBLAS threads, unless the user sets them: handpipe runs its work in partition processes and its matrices are
# small (batched 3x3 .. 24x24 products), so BLAS threads only contend. OpenBLAS also starts its spare threads at
# import and they spin ~0.1 s after each call before sleeping: 0.2 s of the coordinator's CPU on a 1 M-frame
# `ingest glove`, taken from the workers on a 2-core machine (bench/bench_e2e.py, docs/benchmarks.md).
BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")


def single_thread_blas(environ: dict = os.environ) -> None:   # type: ignore[assignment]
    """OPENBLAS_NUM_THREADS=1 before numpy loads, unless one of ``BLAS_THREAD_VARS`` is set."""
    if not any(environ.get(v) for v in BLAS_THREAD_VARS):
        environ["OPENBLAS_NUM_THREADS"] = "1"


def main(argv: list[str] | None = None) -> int:
    """Console-script entry point.  Run as the process's command (``argv`` None: the console script,
    ``python -m handpipe.pipeline``), the process exits right after it returns, so it leaves its objects out of
    the interpreter's final garbage collection (``gc.freeze``): that collection alone took 0.13 s of a
    ``fit retarget`` command's 0.9 s, walking pandas', scipy's and typer's objects just before exit.  Open files
    are flushed and closed, and atexit handlers run, as before; given an ``argv`` (tests, embedding) nothing
    changes."""
    try:
        return _run(argv)
    finally:
        if argv is None:
            gc.freeze()


def _run(argv: list[str] | None) -> int:
    single_thread_blas()
    from . import runner, snapshot

    runner.ACTIVE.clear()
    prev_signals = interrupts.install()   # Ctrl-C and SIGTERM raise KeyboardInterrupt and set a latch
    try:
        with snapshot.session():   # every read of a dataset in this command comes from one snapshot
            rv = root_command().main(args=argv, prog_name="handpipe", standalone_mode=False)
        # Typer turns Ctrl-C into exit code 130 and returns it; a latched interrupt that library code swallowed
        # after the runner's last check (the commit is done then) is still an interrupt
        if rv == 130 or interrupts.pending():
            return _interrupted()
        return rv if isinstance(rv, int) else 0
    except HandpipeError as e:
        _print_error(e)
        return e.exit_code
    except SchemaError as e:  # a table that does not match its schema is a user-facing error too
        _print_error(e)
        return 1
    except (typer.Abort, KeyboardInterrupt):
        return _interrupted()
    except RuntimeError as e:
        # Ctrl-C while a class is being created (a module imported lazily by the command): Python 3.11 wraps an
        # exception raised in a descriptor's __set_name__ (dataclass fields, cached_property) in a RuntimeError
        if isinstance(e.__cause__, KeyboardInterrupt):
            return _interrupted()
        raise
    except typer.Exit as e:
        return e.exit_code
    except ClickException as e:
        e.show()
        return e.exit_code
    except OSError as e:   # disk full, permission, a vanished file: one line naming the path
        where = e.filename or "handpipe"
        hint = ""
        if isinstance(e, PermissionError):
            hint = "; expected a path this user may write (check the permissions of the dataset or output directory)"
        elif e.errno == errno.ENOSPC:
            hint = "; free some space or write the dataset elsewhere (--out)"
        _print_error(f"{where}: {e.strerror or e}" + (f" ({e.filename2})" if getattr(e, "filename2", None) else "")
                     + hint)
        return 1
    finally:
        runner.release_writer_locks()
        snapshot.release_all_pins()
        executors.join_pools()   # the worker processes of a pool shut down without waiting: gone before exit
        interrupts.restore(prev_signals)


if __name__ == "__main__":
    sys.exit(main())

"""The `edge-agent` command line (DESIGN §8).

Exit codes: 0 success, 1 runtime failure, 2 bad usage/config/input, always with one line on
stderr that names what is wrong. Commands that emit data take `--json`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, NoReturn

import click

from . import __version__
from .config import ConfigError
from .plugins import PluginHost, StrictPluginError, default_host


class UsageFailure(click.ClickException):
    """Bad usage, config or input: exit 2 with one clear line."""

    exit_code = 2

    def show(self, file: Any = None) -> None:
        click.echo(f"edge-agent: error: {self.message}", err=True)


class RuntimeFailure(click.ClickException):
    """Something failed while running: exit 1 with one clear line."""

    exit_code = 1

    def show(self, file: Any = None) -> None:
        click.echo(f"edge-agent: error: {self.message}", err=True)


def fail_usage(message: str) -> NoReturn:
    raise UsageFailure(message)


def fail_runtime(message: str) -> NoReturn:
    raise RuntimeFailure(message)


@contextlib.contextmanager
def store_errors() -> Iterator[None]:
    """The store's errors as the CLI's: a file that is no edge-agent database, or a corrupt
    one, is bad input (exit 2); a disk that is full, read-only or failing is a runtime
    failure (exit 1), which the service retries."""
    from .store import BadDatabase, StoreError

    try:
        yield
    except BadDatabase as exc:
        fail_usage(str(exc))
    except StoreError as exc:
        fail_runtime(str(exc))


def check_output(path: Path, *, inputs: Iterable[Path | None] = (), directory: bool | None = False,
                 make_parents: bool = False) -> None:
    """Refuse, before any work, an output that cannot be written or that is one of the
    command's inputs: an export over its own database or a CSV over the video it came from
    would destroy what was recorded. `directory`: the output is a folder (None: either);
    `make_parents`: missing parent folders will be created, so only a file in the way is an
    error."""
    for source in inputs:
        if source is not None and _same_file(path, source):
            fail_usage(f"{path}: is also an input of this command ({source}); it would be "
                       "overwritten")
    if directory is not None and path.exists() and path.is_dir() != directory:
        fail_usage(f"{path}: is a {'file' if directory else 'directory'}")
    folder = path.parent
    if make_parents:
        while not folder.exists() and folder != folder.parent:
            folder = folder.parent
    if folder.exists() and not folder.is_dir():
        fail_usage(f"{path}: {folder} is a file, not a directory")
    if not folder.is_dir():
        fail_usage(f"{path}: no such directory {folder}")
    if not os.access(folder, os.W_OK):
        fail_usage(f"{path}: directory {folder} is not writable")


def check_outputs_differ(*paths: Path | None) -> None:
    """Two outputs of one command must not be one file: the second would replace the first."""
    given = [p for p in paths if p is not None]
    for i, a in enumerate(given):
        for b in given[i + 1:]:
            if _same_file(a, b):
                fail_usage(f"{a} and {b} are the same file; give each output its own")


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or os.path.samefile(a, b)
    except OSError:  # one does not exist (yet), and their resolved paths differ
        return False


_host: PluginHost | None = None


def get_host() -> PluginHost:
    """The plugin host, loaded once per process (tests may replace it with `set_host`)."""
    global _host
    if _host is None:
        _host = default_host()
    return _host


def set_host(host: PluginHost | None) -> None:
    global _host
    _host = host


def emit_json(doc: Any) -> None:
    click.echo(json.dumps(doc, indent=2, default=str))


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="edge-agent")
@click.option("--log-level", default="WARNING", show_default=True,
              type=click.Choice(["DEBUG", "INFO", "WARNING", "ERROR"], case_sensitive=False))
def cli(log_level: str) -> None:
    """Headless recording agent for Reach-to-Grasp workstations."""
    logging.basicConfig(stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger().setLevel(log_level.upper())


def apply_config_log_level(level: str) -> None:
    """A recording logs at its config's `[log] level` unless `--log-level` was given.

    A config without `[log]` means INFO (`Config.log_level`), not the CLI's WARNING: a
    recording's trial starts and device losses belong in the service's journal.
    """
    root = click.get_current_context().find_root()
    if root.get_parameter_source("log_level") is click.core.ParameterSource.DEFAULT:
        logging.getLogger().setLevel(level)


@cli.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document.")
def plugins(as_json: bool) -> None:
    """List every plugin: name, kind, origin, availability and error."""
    rows = get_host().listing()
    if as_json:
        emit_json([{k: r[k] for k in ("name", "kind", "origin", "available", "error", "version")}
                   for r in rows])
        return
    for r in rows:
        state = "ok" if r["available"] else f"UNAVAILABLE: {r['error']}"
        click.echo(f"{r['kind'] or '-':10} {r['name']:20} {r['origin']:14} {state}")


def _add_commands(group: click.Group) -> None:
    """Core commands live in their own modules; plugins add theirs through a hook."""
    from . import cli_record  # noqa: F401  (registers demo, record, process, sessions, export)

    # -- further core command modules register here ----------------------------------------
    from . import cli_calibrate  # noqa: F401  (calibrate chessboard/laser/laser-collect/laser-simulate)
    from . import cli_models  # noqa: F401  (models provision, models list)
    from . import cli_compare  # noqa: F401
    from . import cli_doctor  # noqa: F401  (doctor)
    get_host().call_each("register_commands", cli=group)


def main(argv: list[str] | None = None) -> None:
    try:
        _add_commands(cli)
        code = cli.main(args=argv, prog_name="edge-agent", standalone_mode=False)
    except click.UsageError as exc:
        # click's own form is four lines (usage, hint, blank, error); DESIGN §8 wants one
        see = f" (see '{exc.ctx.command_path} --help')" if exc.ctx is not None else ""
        click.echo(f"edge-agent: error: {exc.format_message()}{see}", err=True)
        sys.exit(exc.exit_code)
    except click.ClickException as exc:  # UsageFailure and RuntimeFailure: already one line
        exc.show()
        sys.exit(exc.exit_code)
    except click.Abort:  # Ctrl-C at a prompt
        click.echo("edge-agent: aborted", err=True)
        sys.exit(1)
    # a config error outside a command's own handling (2), or a broken plugin under
    # EDGE_AGENT_STRICT_PLUGINS=1 (1)
    except (ConfigError, StrictPluginError) as exc:
        click.echo(f"edge-agent: error: {exc}", err=True)
        sys.exit(2 if isinstance(exc, ConfigError) else 1)
    sys.exit(code if isinstance(code, int) else 0)

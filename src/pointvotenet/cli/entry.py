"""The ``pointvotenet`` application, its root options and the console entry point, which turns
every error of this package (:class:`PointVoteNetError`) into one line and exit status 1."""
from __future__ import annotations

import sys
import warnings

import typer

from pointvotenet import __version__
from pointvotenet.errors import PointVoteNetError

app = typer.Typer(
    name="pointvotenet",
    help="Find known rigid objects in depth images and point clouds and return their 6-DoF pose (PointVoteNet).",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"pointvotenet {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", help="Print the version and exit.", callback=_version, is_eager=True),
) -> None:
    """PointVoteNet (Hagelskjaer & Buch): PointNet proposals, keypoint segmentation, rotational subgroup voting, ICP."""



def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"warning: {message}", file=sys.stderr)



def main() -> None:
    """Console entry point: run the app, turning package errors into one line and exit 1.

    Anything else that escapes (a bug, or a failure no check foresaw) is one line too, with
    the hint to rerun with ``--debug`` for the traceback.
    """
    warnings.showwarning = _one_line_warning
    debug = "--debug" in sys.argv[1:]
    if debug:
        sys.argv.remove("--debug")
    try:  # typer 0.2x carries its own copy of click
        from typer._click import exceptions as click
    except ImportError:
        from click import exceptions as click

    try:
        code = app(standalone_mode=False)  # click's errors come here, to be printed in one line
        if isinstance(code, int) and code:
            sys.exit(code)
    except click.NoArgsIsHelpError:  # the help is printed already
        sys.exit(2)
    except click.UsageError as exc:
        where = exc.ctx.command_path if exc.ctx else "pointvotenet"
        message = " ".join(exc.format_message().split())
        print(f"error: {message} (see '{where} --help')", file=sys.stderr)
        sys.exit(exc.exit_code)
    except click.ClickException as exc:
        print(f"error: {' '.join(exc.format_message().split())}", file=sys.stderr)
        sys.exit(exc.exit_code)
    except PointVoteNetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    except OSError as exc:
        if debug:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"error: {where}{exc.strerror or exc} (rerun with --debug for the traceback)", file=sys.stderr)
        sys.exit(1)
    except Exception as exc:  # noqa: BLE001 - the last line of defence, see the docstring
        if debug:
            raise
        print(f"error: unexpected {exc.__class__.__name__}: {exc} (rerun with --debug for the traceback)", file=sys.stderr)
        sys.exit(1)

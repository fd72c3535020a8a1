"""The ``lpvds`` command. One module per command (``lpvds.cli.learn`` for ``lpvds learn``, ...), each
with ``register(subparsers)`` and ``cmd_NAME(args) -> exit status``; they parse flags and print, and
leave the work to the library (lpvds), the coordinator, the workers and the runtime."""

from __future__ import annotations

import argparse
import importlib
import io
import os
import sys

from lpvds import extras
from lpvds.cli.common import EXIT_ERROR, EXIT_NOT_CERTIFIED, EXIT_OK, EXIT_TIMEOUT  # noqa: F401 (the exit codes)
from lpvds.errors import LPVDSError
from lpvds.procs import Stopped

#: the commands in the order ``lpvds --help`` lists them (module lpvds.cli.NAME, command NAME with - for _)
COMMANDS = ("learn", "worker", "router", "certs", "check", "plot", "simulate", "runtime", "bench", "ik_demos",
            "demos", "grasp", "record_demos", "stack", "demo", "deploy_files", "examples")


def version() -> str:
    """The installed distribution's version (importlib.metadata), else the package's own."""
    from importlib import metadata
    try:
        return metadata.version("lpvds-compose")
    except metadata.PackageNotFoundError:   # a source tree on sys.path, not installed
        from lpvds import __version__
        return __version__


class DefaultsHelp(argparse.HelpFormatter):
    """--help shows every option's default, "(default: X)", unless its help already says it (or
    it has none: None, a flag's False)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if ("%(default)" in text or "default" in text.lower() or action.default in (None, False, argparse.SUPPRESS)
                or not action.option_strings or isinstance(action, (argparse._HelpAction, argparse._VersionAction))):
            return text
        return f"{text} (default: %(default)s)".lstrip()


def show_defaults(parser: argparse.ArgumentParser) -> None:
    """The defaults formatter on the parser and every subcommand's parser (also those added later)."""
    parser.formatter_class = DefaultsHelp
    for action in parser._actions:
        if action.help is None and action.option_strings and action.default not in (None, False, argparse.SUPPRESS):
            action.help = "(default: %(default)s)"   # argparse shows no help line for help=None
        if isinstance(action, argparse._SubParsersAction):
            for sp in action.choices.values():
                show_defaults(sp)


def build_parser() -> argparse.ArgumentParser:
    """The ``lpvds`` parser: one subcommand per module of COMMANDS (each module's ``register``)."""
    p = argparse.ArgumentParser(prog="lpvds", description="Certified compositional LPV-DS learning.")
    p.add_argument("--version", action="version", version=f"lpvds {version()}")
    sub = p.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        importlib.import_module(f"lpvds.cli.{name}").register(sub)
    show_defaults(p)
    return p


class ReaderMayLeave(io.TextIOBase):
    """sys.stdout for a command whose reader may go away (`lpvds learn ... | head -3`): the rest of
    the output is dropped (standard output becomes /dev/null) and the work, its files included, is
    finished as if nobody had left."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text: str) -> int:
        """Write to the stream; once the reader has gone, drop the text (its length is returned)."""
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            self._drop()
            return len(text)

    def flush(self) -> None:
        """Flush the stream; a reader that has gone is not an error."""
        try:
            self._stream.flush()
        except BrokenPipeError:
            self._drop()

    def _drop(self) -> None:
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, self._stream.fileno())
        os.close(null)

    def fileno(self) -> int:
        """The wrapped stream's file descriptor."""
        return self._stream.fileno()

    def isatty(self) -> bool:
        """Whether the wrapped stream is a terminal."""
        return self._stream.isatty()

    @property
    def encoding(self):
        """The wrapped stream's encoding."""
        return self._stream.encoding


def main(argv: list[str] | None = None) -> int:
    """The ``lpvds`` entry point: parse argv (default sys.argv[1:]), run the command, return its exit code."""
    stdout = sys.stdout
    if hasattr(stdout, "fileno") and not isinstance(stdout, ReaderMayLeave):
        try:
            stdout.fileno()
            sys.stdout = ReaderMayLeave(stdout)
        except (OSError, ValueError, io.UnsupportedOperation):   # a captured stream without a descriptor
            pass
    try:
        return _main(argv)
    finally:
        sys.stdout = stdout


def _main(argv: list[str] | None) -> int:
    if (sys.argv[1:] if argv is None else list(argv)) == ["--version"]:   # answered before any command is imported
        print(f"lpvds {version()}")
        return EXIT_OK
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except extras.MissingExtra as e:
        print(e, file=sys.stderr)
        return EXIT_ERROR
    except Stopped as e:
        print(f"lpvds {args.command}: stopped by {e.name}", file=sys.stderr)
        return e.exit_code
    except ImportError as e:  # an extra's module that a pre-check did not foresee
        missing = extras.from_import_error(args.command, e)
        if missing is None:
            raise
        print(missing, file=sys.stderr)
        return EXIT_ERROR
    except (LPVDSError, OSError) as e:
        print(f"lpvds {args.command}: error: {e}", file=sys.stderr)
        return getattr(e, "exit_code", EXIT_ERROR)   # coordinator.backend.WorkerTimeout: EXIT_TIMEOUT
    except KeyboardInterrupt:
        print(f"lpvds {args.command}: interrupted", file=sys.stderr)
        return 130

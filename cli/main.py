"""``qoq``: the command line. This package is the composition root: the only code that wires
indexer, server, client and eval together (each subcommand imports its part lazily, so
``qoq stream`` on a teleop station never imports torch)."""
from __future__ import annotations

import argparse
import os
import sys

def _offline(sub: argparse._SubParsersAction) -> None:
    from . import offline

    offline.register(sub)


def _optional(sub: argparse._SubParsersAction, module: str) -> None:
    import importlib

    try:
        importlib.import_module(f"qoq.cli.{module}").register(sub)
    except ModuleNotFoundError as e:
        if not e.name or not e.name.startswith("qoq.cli"):
            raise


class DefaultsFormatter(argparse.HelpFormatter):
    """Help that names each option's default where its own text does not (``(default: 2000)``); none for
    flags, unset options and those whose text already says it."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        d = action.default
        if (text == argparse.SUPPRESS or not action.option_strings or d is None or d is argparse.SUPPRESS
                or isinstance(d, bool) or d == [] or "default" in text or not isinstance(d, (int, float, str, tuple))):
            return action.help
        shown = ",".join("none" if x is None else str(x) for x in d) if isinstance(d, tuple) else "%(default)s"
        return f"{text} (default: {shown})".lstrip()


class Parser(argparse.ArgumentParser):
    """Every qoq (sub)command's parser: help with defaults (:class:`DefaultsFormatter`)."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", DefaultsFormatter)
        super().__init__(*args, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="qoq", description="QoQ: rank robot demonstrations by gradient influence "
               "on a small validation set (Quality over Quantity).")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _offline(sub)
    for module in ("serving", "top", "discard", "store", "harness"):
        _optional(sub, module)
    return p


def _close_bars() -> None:
    """End progress bars a failure left open, so the error starts a line of its own (it was printed on the
    bar's line, and the bar drawn again after it)."""
    tq = sys.modules.get("tqdm")
    for bar in list(getattr(getattr(tq, "tqdm", None), "_instances", ()) or ()):
        try:
            bar.close()
        except Exception:  # noqa: BLE001 -- a bar that cannot close must not hide the error
            pass


LOG_BAR_S = "30"  # seconds between a progress bar's lines when stderr is a log, not a terminal


def _quiet_bars_in_logs() -> None:
    """A progress bar redraws in place on a terminal; into a log file each redraw is a line: a 9-minute
    ``qoq eval paper`` wrote 170 KB of them (the eval walkthrough). Off a terminal, a bar writes at most every
    30 s (tqdm's TQDM_MININTERVAL, unless it is set)."""
    try:
        tty = sys.stderr.isatty()
    except (AttributeError, ValueError):
        tty = False
    if not tty and "tqdm" not in sys.modules:  # (tqdm reads it when first imported: later it would only leak)
        os.environ.setdefault("TQDM_MININTERVAL", LOG_BAR_S)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _quiet_bars_in_logs()
    from qoq.indexer.errors import QoQError

    from .interrupts import terminate_as_interrupt

    name = " ".join(x for x in (args.command, getattr(args, "index_cmd", None), getattr(args, "eval_cmd", None),
                                          getattr(args, "store_cmd", None)) if x)
    try:
        with terminate_as_interrupt():  # (qoq serve puts in its own once it listens: a clean stop, exit 0)
            return int(args.func(args) or 0)
    except BrokenPipeError:  # stdout went away (`qoq top | head -1`): nothing to say, and nowhere to say it
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # (so the exit flush does not fail too)
        return 1
    except (QoQError, OSError) as e:  # OSError: missing/unwritable paths, a file where a folder goes, ...
        _close_bars()
        interrupt = _interrupt_under(e)
        if interrupt is not None:  # (an OSError a C extension raised around a Ctrl-C)
            return _interrupted(name, interrupt)
        print(f"qoq {name}: error: {e}", *getattr(e, "__notes__", ()), file=sys.stderr)
        return 2
    except Exception as e:
        _close_bars()
        interrupt = _interrupt_under(e)
        if interrupt is not None:  # (Ctrl-C inside numba's compiled code, robosuite's: a SystemError around it)
            return _interrupted(name, interrupt)
        archive = sys.modules.get("qoq.client.archive")
        if archive is not None and isinstance(e, archive.ArchiveError):
            print(f"qoq {name}: error: {e}", file=sys.stderr)
            return 2
        grpc = sys.modules.get("grpc")
        if grpc is not None and isinstance(e, grpc.RpcError):  # a server said no, or is not there
            print(f"qoq {name}: error: server answered {e.code().name}: {e.details()}", file=sys.stderr)
            return 2
        raise
    except KeyboardInterrupt as e:
        _close_bars()
        return _interrupted(name, e)


def _interrupt_under(e: BaseException) -> KeyboardInterrupt | None:
    """The interrupt an error was raised from, if any: a C extension that a Ctrl-C reached mid-call (numba's
    dispatcher under robosuite's controllers) turns it into ``SystemError: ... returned a result with an
    exception set``, the interrupt its cause -- a traceback and exit 1 where a Ctrl-C ends with exit 130."""
    seen: set[int] = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def _interrupted(name: str, e: KeyboardInterrupt) -> int:
    import signal

    signum = getattr(e, "signum", None)  # (qoq.indexer.errors.Terminated: a SIGTERM / SIGHUP)
    try:
        print(f"qoq {name}: interrupted" + (f" ({signal.Signals(signum).name})" if signum else ""), file=sys.stderr)
    except OSError:  # (a SIGHUP: the terminal is gone)
        pass
    return 128 + signum if signum else 130


if __name__ == "__main__":
    sys.exit(main())

"""A Ctrl-C that reached numba's compiled code mid-call (robosuite's controllers, in `qoq eval paper`) surfaced as
``SystemError: CPUDispatcher(...) returned a result with an exception set``: a traceback and exit 1 (the eval
walkthrough, once in three interrupts). An error raised from an interrupt ends as the interrupt does."""
from __future__ import annotations

import pytest

from qoq.cli import main as cli_main


def _run_raising(monkeypatch, exc: BaseException) -> int:
    parser = cli_main.build_parser()

    def boom(_args):
        raise exc
    real = parser.parse_args
    monkeypatch.setattr(cli_main, "build_parser", lambda: parser)
    monkeypatch.setattr(parser, "parse_args", lambda argv=None: (lambda ns: (setattr(ns, "func", boom), ns)[1])(real(argv)))
    return cli_main.main(["top", "--server", "127.0.0.1:1"])


def _from_interrupt() -> SystemError:
    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as k:
            raise SystemError("CPUDispatcher(<function opspace_matrices>) returned a result with an exception set") from k
    except SystemError as e:
        return e


def test_a_system_error_raised_from_an_interrupt_ends_as_an_interrupt(monkeypatch, capsys):
    assert _run_raising(monkeypatch, _from_interrupt()) == 130
    err = capsys.readouterr().err
    assert "qoq top: interrupted" in err and "Traceback" not in err


def test_other_errors_still_raise(monkeypatch):
    with pytest.raises(SystemError):
        _run_raising(monkeypatch, SystemError("a real one"))

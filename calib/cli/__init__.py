"""The ``calib`` command line.

Each subcommand lives in its own module of this package and exposes
``register(subparsers)``, which adds its parser and sets ``func`` (a callable
taking the parsed arguments and returning an exit code). Heavy imports happen
inside ``func`` so that ``calib --help`` stays fast.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import signal
import sys
from collections.abc import Iterator, Sequence

__all__ = ["main", "build_parser"]

#: Subcommands, in the order ``calib --help`` lists them (module: ``-`` as ``_``).
COMMANDS: tuple[str, ...] = (
    "session",
    "cell",
    "recalibrate",
    "fit",
    "detect",
    "target",
    "check",
    "heights",
    "report",
    "export",
    "devices",
    "import-openpnp",
)

#: One example per subcommand, printed at the end of its ``--help`` (each must parse:
#: tests/test_cli_help.py). Paths are the repository's own files where there are any;
#: ``runs/sim-20261219-120000`` stands for the folder a session wrote.
EXAMPLES: dict[str, str] = {
    "devices": "calib devices --stills stills/",
    "session": "calib session configs/sim.toml",
    "cell": "calib cell configs/pnp_sim.toml --dry-run",
    "recalibrate": "calib recalibrate sample_data",
    "fit": "calib fit sample_data/pairs.csv",
    "detect": "calib detect sample_data/frame_00.png --tag-id 0",
    "target": "calib target --family tag36h11 --id 3 --size-mm 10 --out tag3.pdf",
    "check": "calib check runs/sim-20261219-120000 --points 3",
    "report": "calib report runs/sim-20261219-120000",
    "export": "calib export runs/sim-20261219-120000/calibration.json --format yaml-opencv "
              "--out cal.yml",
    "heights": "calib heights bed/calibration.json spacer/calibration.json --z 0 1.6 "
               "--out calibration.json",
    "import-openpnp": "calib import-openpnp ~/.openpnp2/machine.xml --out my_cell.toml",
}

#: Commands whose example needs what no simulated cell gives (reason, as in
#: tests/docexamples.REASONS): the reference page marks the example ``not-run:REASON``.
EXAMPLE_NEEDS: dict[str, str] = {"heights": "recording"}

#: What ``calib`` alone prints: the few commands a newcomer needs first.
FIRST_STEPS = """\
calib: camera-to-stage calibration for pick-and-place cells.

First steps (each runs on the simulated cell, no hardware needed):
  calib session                           calibrate the simulated camera-on-stage cell
  calib report runs/<session folder>      the HTML report of that calibration
  calib cell --dry-run                    the moves a pick-and-place cell calibration sends
  calib cell                              calibrate the simulated pick-and-place cell

Your own machine:
  calib devices                           its serial ports and cameras, with their values
  cp configs/pnp_sim.toml my_cell.toml    a profile to edit (configs/: one per controller)
  calib cell my_cell.toml --dry-run       then: calib cell my_cell.toml
  calib session my_camera.toml            a camera over a stage, without a nozzle

Every command: calib --help; one command's options and an example: calib COMMAND --help.
Guides: README.md; docs/operator.md (at the machine), docs/cell.md (pick-and-place),
docs/api.md (scripts), docs/offline.md (recordings, reports, exports).
"""


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with every available subcommand."""
    from calib import __version__

    parser = argparse.ArgumentParser(
        prog="calib",
        description="Camera-to-stage calibration for pick-and-place cells.",
    )
    parser.add_argument("--version", action="version", version=f"calib {__version__}",
                        help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"calib.cli.{name.replace('-', '_')}")
        except ModuleNotFoundError as exc:
            if exc.name == f"calib.cli.{name.replace('-', '_')}":
                continue  # subcommand not built yet
            raise
        module.register(sub)
    from calib.cli.options import EXAMPLE_HEADING, HelpFormatter

    parser.formatter_class = HelpFormatter
    for name, p in sub.choices.items():
        p.formatter_class = HelpFormatter
        if p.epilog is None and name in EXAMPLES:
            p.epilog = f"{EXAMPLE_HEADING}\n  {EXAMPLES[name]}"
    parser.epilog = f"{EXAMPLE_HEADING}\n  {EXAMPLES['session']}"
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``calib`` console script; returns the exit code."""
    from calib.errors import CalibError

    try:
        from drivers.errors import StageError
    except ModuleNotFoundError:  # pragma: no cover - drivers always ships with calib
        StageError = CalibError  # type: ignore[misc,assignment]  # noqa: N806

    from calib.errors import Terminated

    if not (sys.argv[1:] if argv is None else list(argv)):
        print(FIRST_STEPS, end="")  # `calib` alone: where to start, not a usage error
        return 0
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        with _stop_signals_as_interrupt(), _library_warnings_quiet():
            return int(args.func(args) or 0)
    except (CalibError, StageError) as exc:
        print(f"calib {args.command}: error: {exc}", file=sys.stderr)
        _print_notes(exc)
        return 2
    except Terminated as exc:  # SIGTERM / SIGHUP: like Ctrl-C, exit 128 + the signal
        print(f"calib {args.command}: terminated ({exc.name})", file=sys.stderr)
        _print_notes(exc)
        return 128 + exc.signum
    except KeyboardInterrupt as exc:
        print(f"calib {args.command}: interrupted", file=sys.stderr)
        _print_notes(exc)
        return 130
    except BrokenPipeError:  # `calib detect ... | head`: the reader left, not an error of ours
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # keep the interpreter's final flush quiet
        return 0
    except OSError as exc:  # an I/O failure no command anticipated (disk full, I/O error)
        print(f"calib {args.command}: error: {exc}", file=sys.stderr)
        _print_notes(exc)
        return 2


@contextlib.contextmanager
def _library_warnings_quiet() -> Iterator[None]:
    """numpy's RuntimeWarnings (an overflow deep inside a fit, with a source path) are not
    for the terminal: what a user can act on is said in the command's own words. Python's
    ``-W`` options (or PYTHONWARNINGS) still show them to whoever asks."""
    import warnings

    if sys.warnoptions:
        yield
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


@contextlib.contextmanager
def _stop_signals_as_interrupt() -> Iterator[None]:
    """SIGTERM (systemd, ``docker stop``, a CI cancel) and SIGHUP (the terminal closed)
    raise :class:`calib.errors.Terminated`, a KeyboardInterrupt: every command stops
    the way it stops on Ctrl-C (the stage halted, the recording marked ``interrupted``,
    the resume command printed). Only the first signal raises; a repeat while the
    command cleans up is ignored (SIGKILL still ends it). The previous handlers are
    restored on the way out (``main`` is also called in-process, by tests and scripts).
    """
    from calib.errors import Terminated

    sigs = [s for s in (getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None))
            if s is not None]
    raised = False

    def handler(signum: int, frame: object) -> None:
        nonlocal raised
        if not raised:
            raised = True
            raise Terminated(signum)

    try:
        previous = {s: signal.signal(s, handler) for s in sigs}
    except ValueError:  # not the main thread: signals cannot be handled here
        previous = {}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


def _print_notes(exc: BaseException) -> None:
    """What the code added to an error on its way up (PEP 678 notes): where the data are,
    the config key to change, the command that continues."""
    for note in getattr(exc, "__notes__", ()):
        print(f"  {note}", file=sys.stderr)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""Arguments several ``calib`` commands share: the configuration file, the help's example.

A configuration is given the way people type it, ``calib session my.toml``, or with
``--config my.toml``; both mean the same (:func:`add_config_argument`,
:func:`config_path`). Every ``--help`` ends with one example command line
(:class:`HelpFormatter` keeps it verbatim; the examples are ``calib.cli.EXAMPLES``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_config_argument", "config_path", "HelpFormatter", "EXAMPLE_HEADING"]

#: How the example paragraph at the end of every ``--help`` starts.
EXAMPLE_HEADING = "Example:"


class HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, but the example paragraph keeps its lines as written."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        if text.startswith(EXAMPLE_HEADING):
            return "\n".join(indent + line for line in text.splitlines())
        return super()._fill_text(text, width, indent)


def add_config_argument(p: argparse.ArgumentParser, *, default: str) -> None:
    """Add the configuration as an optional positional ``CFG`` and as ``--config CFG``.

    Parameters
    ----------
    p : argparse.ArgumentParser
        The subcommand's parser (call this before any other positional argument is
        added only if the configuration is to come first).
    default : str
        What is used without one, in words (shown in the help).
    """
    p.add_argument("config_positional", nargs="?", metavar="CFG",
                   help=f"configuration file (TOML); default: {default}")
    p.add_argument("--config", metavar="CFG", help="the same, as an option")


def config_path(args: argparse.Namespace) -> str | None:
    """The configuration file the user gave (positionally or with ``--config``), or None.

    Raises
    ------
    ConfigError
        Both forms were given with different files, or the positional argument is a
        session or cell folder (the user meant ``--resume``).
    """
    from calib.errors import ConfigError

    pos = getattr(args, "config_positional", None)
    opt = getattr(args, "config", None)
    if pos is not None and opt is not None and Path(pos) != Path(opt):
        raise ConfigError(f"two configurations given ({pos} and --config {opt}): give one")
    path = pos if pos is not None else opt
    if path is not None and Path(path).is_dir():
        folder = Path(path)
        if (folder / "config.toml").is_file() and hasattr(args, "resume"):
            command = getattr(args, "command", "session")
            raise ConfigError(
                f"{path} is a recording folder, not a configuration file: to continue it, "
                f"`calib {command} --resume {path}`; to run again with its configuration, "
                f"`calib {command} {folder / 'config.toml'}`")
        raise ConfigError(f"{path} is a folder: expected a configuration file (TOML)")
    return path

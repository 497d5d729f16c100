"""The rich console the commands print to: wrapped on a terminal, whole lines in a pipe."""

from __future__ import annotations

import os
from typing import Any

__all__ = ["make_console"]

#: Width tables are laid out in when the output is not a terminal (a pipe, a file, a CI
#: log): wide enough for every table the commands print, so no cell wraps.
PIPE_WIDTH = 200


def make_console(*, stderr: bool = False) -> Any:
    """A :class:`rich.console.Console` that wraps text only on a terminal.

    On a terminal rich fits everything to the window as usual. Piped or redirected,
    rich would wrap at 80 columns mid-phrase; here text is never wrapped
    (``soft_wrap``) and tables are laid out :data:`PIPE_WIDTH` wide, unless
    ``COLUMNS`` says otherwise.
    """
    from rich.console import Console

    console = Console(stderr=stderr)
    if not console.is_terminal:
        console.soft_wrap = True
        if "COLUMNS" not in os.environ:
            console.width = max(console.width, PIPE_WIDTH)
    return console

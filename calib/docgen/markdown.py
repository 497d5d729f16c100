"""Text for the cells of a Markdown table."""

from __future__ import annotations

import re

__all__ = ["cell"]


def cell(text: object) -> str:
    """One table cell: on one line, ``|`` escaped, ``<word`` not taken for an HTML tag,
    reStructuredText's double backquotes as Markdown's single ones."""
    s = " ".join(str(text).replace("|", "\\|").split())
    s = re.sub(r"``([^`]+)``", r"`\1`", s)
    return re.sub(r"<(?=[A-Za-z/])", "&lt;", s)

"""HTML pieces shared by the report's sections: style sheet, escaping, number formats."""

from __future__ import annotations

import html
import math
from typing import Any

__all__ = ["CSS", "esc", "fmt", "img"]


#: The page's style sheet (inline: the report is one self-contained file).
CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,sans-serif;margin:24px auto;
max-width:1180px;color:#1d2329;line-height:1.4;padding:0 16px}
h1{font-size:1.6em;margin-bottom:.2em}h2{font-size:1.2em;margin-top:1.6em;
border-bottom:2px solid #d6dde4;padding-bottom:.2em}
table{border-collapse:collapse;font-size:.88em;margin:.4em 0}
th,td{padding:3px 9px;border-bottom:1px solid #e3e8ee;text-align:right}
th{background:#f1f4f7}td.l,th.l{text-align:left}
tr.outlier td{background:#fde8e8;color:#9b1c1c;font-weight:600}
tr.theta td{color:#6b4e9b}tr.best td{font-weight:700}
.ok{color:#17803d;font-weight:700}.bad{color:#b91c1c;font-weight:700}
.failed{background:#fde8e8;border:3px solid #b91c1c;color:#7f1010;padding:10px 14px;
margin:10px 0;font-size:1.1em}.failed ul{margin:.3em 0}
.warn{background:#fff7e0;border-left:4px solid #e0a800;padding:6px 10px;margin:6px 0}
.grid{display:flex;flex-wrap:wrap;gap:18px;align-items:flex-start}
figure{margin:0;max-width:575px}figcaption{font-size:.85em;color:#4a5560}
img.plot{max-width:100%;height:auto;border:1px solid #e3e8ee}
.thumbs figure{width:176px}.thumbs img{border:1px solid #aab4be}
.kv td:first-child{text-align:left;color:#4a5560}.kv td{text-align:left}
.muted{color:#6a7580;font-size:.85em}
"""


def esc(x: Any) -> str:
    """``x`` as HTML text (attribute-safe)."""
    return html.escape(str(x), quote=True)


def fmt(v: Any, scale: float = 1.0, digits: int = 4, signed: bool = False) -> str:
    """``v × scale`` with ``digits`` significant digits; "—" for missing or non-finite."""
    try:
        f = float(v) * scale
    except (TypeError, ValueError):
        return "—"
    if not math.isfinite(f):
        return "—"
    return f"{f:+.{digits}g}" if signed else f"{f:.{digits}g}"


def img(b64: str, alt: str, ident: str, cls: str = "plot") -> str:
    """An ``<img>`` with the PNG embedded as a data URI."""
    return (f'<img class="{cls}" id="{esc(ident)}" alt="{esc(alt)}" '
            f'src="data:image/png;base64,{b64}">')


"""JSON at sitelens' boundaries: reading input files with one-line errors, and writing values
that JSON can carry."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from sitelens.errors import FormatError


def read_json(path: str | os.PathLike[str], what: str) -> Any:
    """The parsed contents of ``path``; ``what`` names the file's role in the error message.

    Raises :class:`FormatError` ``"<path>: cannot read <what>: <reason>"`` when the file cannot be
    read and ``"<path>: not valid JSON: <reason>"`` when it does not parse.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")      # a byte-order mark, as some editors write, is fine
    except OSError as e:
        raise FormatError(f"{p}: cannot read {what}: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise FormatError(f"{p}: not valid JSON: not UTF-8 ({e.reason} at byte {e.start})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise FormatError(f"{p}: not valid JSON: {e.msg} (line {e.lineno})") from None
    except RecursionError:
        raise FormatError(f"{p}: not valid JSON for {what}: nested too deep") from None
    except ValueError as e:            # an integer of more digits than Python converts
        raise FormatError(f"{p}: not valid JSON for {what}: {e}") from None


def shown(v: Any, limit: int = 40) -> str:
    """A value as an error message shows it: its repr, cut after ``limit`` characters ("…")."""
    try:
        r = repr(v)
    except ValueError:                 # an int of more digits than Python writes out (or holds one)
        return f"an integer of {v.bit_length()} bits" if isinstance(v, int) else f"a {type(v).__name__} too large to show"
    return r if len(r) <= limit else r[:limit] + "…"


def is_number(v: Any) -> bool:
    """A JSON number: an int or float, not a boolean (``true`` is no number of metres)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def finite_float(v: Any) -> float | None:
    """A JSON number as a finite float; None for a non-number, a boolean, NaN or an infinity, and
    an integer too large for a float (``10**400``, which ``float()`` refuses)."""
    if not is_number(v):
        return None
    try:
        f = float(v)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


def finite(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by None, through dicts, lists and tuples
    (JSON has no NaN or infinity; Python writes ``NaN``, which browsers reject)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    return obj

"""Text that sitelens stores and exports (names, labels, notes): one rule for every way in."""
from __future__ import annotations

import re

#: C0 controls but tab and line breaks
_CONTROL = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")


def plain_text(v: str, what: str, *, lines: bool = False) -> str:
    """``v`` if it is text XML and UTF-8 can carry: no control characters (tab and line breaks
    only where ``lines``), no lone surrogate halves and neither of the noncharacters U+FFFE and
    U+FFFF (XML 1.0 has no such character: a BCF title of one came out empty, and invalid);
    ValueError naming ``what`` otherwise."""
    bad = _CONTROL.search(v) if lines else re.search("[\x00-\x1f\x7f]", v)
    if bad:
        raise ValueError(f"{what}: control character U+{ord(bad.group()):04X} is not allowed")
    try:
        v.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError(f"{what}: not valid Unicode text (a lone surrogate)") from None
    bad = re.search("[\ufffe\uffff]", v)
    if bad:
        raise ValueError(f"{what}: U+{ord(bad.group()):04X} is not a character (XML cannot carry it)")
    return v


def text_problem(v: str, what: str, *, lines: bool = False) -> str | None:
    """Why :func:`plain_text` refuses ``v`` (its message, naming ``what``), or None."""
    try:
        plain_text(v, what, lines=lines)
    except ValueError as e:
        return str(e)
    return None

"""Reading a JSON input file with the one-line errors every boundary of sitelens gives."""
from __future__ import annotations

import json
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
        text = p.read_text()
    except OSError as e:
        raise FormatError(f"{p}: cannot read {what}: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise FormatError(f"{p}: not valid JSON: {e}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise FormatError(f"{p}: not valid JSON: {e.msg} (line {e.lineno})") from None

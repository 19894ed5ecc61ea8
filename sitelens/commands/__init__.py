"""CLI verbs, one module each; argument types shared by several."""
from __future__ import annotations

import argparse


def seed(text: str) -> int:
    """argparse type of ``--seed``: a whole number of 0 or more (numpy's generators refuse a
    negative seed with a traceback)."""
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number of 0 or more, got {text!r}")
    return v

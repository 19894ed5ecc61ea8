"""One error tree for every boundary of sitelens.

The CLI turns a :class:`SitelensError` into one line on stderr and exit code 2; the
server turns it into a 4xx answer or a per-frame error status.
"""
from __future__ import annotations


class SitelensError(Exception):
    """Base of every error that sitelens raises on purpose (bad input, bad state)."""


class Terminated(BaseException):
    """SIGTERM, raised where Python next runs (pycolmap looks for signals between photos and
    pairs), so that a run's temp folder is removed as on Ctrl-C (``outdir.sigterm_raises``)."""


class InputError(SitelensError, ValueError):
    """User input is wrong: a value, a count, a shape. The message names the file and field."""


class FormatError(SitelensError, ValueError):
    """A file cannot be parsed: unreadable image, truncated JPEG, garbage telemetry."""


class SiteError(SitelensError):
    """A site folder is missing, not a site, or its store is inconsistent."""

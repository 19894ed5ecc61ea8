"""Server settings: typed defaults, validated once at start.

Sizes are bytes, times seconds. A ``registrar_factory`` builds the per-stream frame
registrar (one per stream, used by one worker thread only); the default wraps the site's
feature/fiducial :class:`~sitelens.register.pipeline.Registrar` in a
:class:`~sitelens.register.track.LiveRegistrar` (keyframes by features, KLT between).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from sitelens.errors import InputError

if TYPE_CHECKING:  # pragma: no cover
    from sitelens.register.track import FrameRegistrar
    from sitelens.site import Site


@dataclass(frozen=True)
class Settings:
    """What a server serves and how.

    ``site_dirs``: site folders (each a :class:`~sitelens.site.Site`), served under their
    ``site.json`` name. ``auth``: False only for local experiments (every request is an
    operator). ``tokens_per_stream``: Gabriel-style flow-control tokens a stream holds;
    ``max_queued_frames``: frames a stream keeps waiting for its worker (older ones are
    dropped, freshest wins). ``max_frame_pixels``: the largest frame decoded (width × height,
    read from the image's header first). ``send_queue_max``: server→client messages buffered for a
    stream before it is closed as a slow reader; ``send_timeout_s``: longest one send may
    block. ``registration``: the base registration method on keyframes (``auto``,
    ``features``, ``fiducial``, ``gps``); ``live_mode``: ``track`` (KLT between keyframes) or
    ``every`` (the base method on every frame).
    """

    site_dirs: tuple[Path, ...]
    auth: bool = True
    max_frame_bytes: int = 8 * 1024 * 1024
    max_frame_pixels: int = 64_000_000
    max_header_bytes: int = 16 * 1024
    tokens_per_stream: int = 2
    max_queued_frames: int = 1
    send_queue_max: int = 64
    send_timeout_s: float = 10.0
    registration: str = "auto"
    live_mode: str = "track"
    keyframe_interval: int = 10
    store_registrations: bool = True
    registrar_factory: Callable[["Site"], "FrameRegistrar"] | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "site_dirs", tuple(Path(p) for p in self.site_dirs))
        if not self.site_dirs:
            raise InputError("serve: give at least one site folder")
        for name in ("max_frame_bytes", "max_frame_pixels", "max_header_bytes", "tokens_per_stream", "max_queued_frames",
                     "send_queue_max", "keyframe_interval"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"settings.{name}: must be at least 1, got {getattr(self, name)}")
        if not self.send_timeout_s > 0:
            raise InputError(f"settings.send_timeout_s: must be positive, got {self.send_timeout_s}")
        if self.live_mode not in ("track", "every"):
            raise InputError(f"settings.live_mode: must be 'track' or 'every', got {self.live_mode!r}")
        if self.registration not in ("auto", "features", "fiducial", "gps"):
            raise InputError(f"settings.registration: unknown method {self.registration!r}")

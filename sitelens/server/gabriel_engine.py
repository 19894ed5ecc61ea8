"""sitelens registration as a Gabriel 5.x cognitive engine (optional extra ``sitelens[gabriel]``).

A drone that already speaks Gabriel (cmusatyalab/gabriel, as in the paper and CMU's SteelEagle)
can send its frames to :class:`RegistrationEngine` and get back the same registration JSON as
``sitelens register`` / the sitelens stream endpoint.

Messages (``gabriel_protocol.v1``): the client sends ``FromClient.registration`` once, then
``FromClient.input`` with an ``InputFrame``:

* ``payload_type = IMAGE``, ``byte_payload`` = JPEG/PNG bytes (no telemetry), or
* ``payload_type = OTHER``, ``byte_payload`` = one line of compact JSON, ``\\n``, then the
  JPEG/PNG bytes. The JSON object may hold ``"name"`` (the frame's name) and ``"telemetry"``
  (the fields of :class:`~sitelens.io.telemetry.TelemetryRecord`: ``t_s``, ``lat``, ``lon``,
  ``abs_alt_m``, ``gimbal_yaw_deg``, …).

The engine answers ``Result.string_result`` = the registration JSON (``status`` says whether it
registered; a frame that does not register is still a SUCCESS of the engine), or a
``WRONG_INPUT_FORMAT`` status naming what is wrong with the input. Gabriel's token flow control
(``num_tokens``) and its bounded input queue (``input_queue_maxsize``: a full queue answers
``SERVER_DROPPED_FRAME``) keep the latency bounded.

Run it with ``python -m sitelens.server.gabriel_engine SITE --port 9099``. Traps: Gabriel's
WebSocket server binds ``localhost`` only; never install ``gabriel-client`` in the sitelens venv
(it pulls in ``opencv-python``, which overwrites the contrib ``cv2``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable

from sitelens.errors import FormatError, InputError, SitelensError, Terminated

logger = logging.getLogger(__name__)

ENGINE_ID = "sitelens-register"
MAX_HEADER_BYTES = 16 * 1024


def _gabriel():
    try:
        from gabriel_protocol.v1 import gabriel_pb2
        from gabriel_server import cognitive_engine
    except ImportError as e:  # pragma: no cover - the extra is installed in this venv
        raise SitelensError("the Gabriel adapter needs the optional extra: pip install 'sitelens[gabriel]'") from e
    return gabriel_pb2, cognitive_engine


def parse_telemetry(d: Any, what: str) -> Any:
    """A :class:`TelemetryRecord` from a JSON object; :class:`FormatError` naming the bad field."""
    from sitelens.io.telemetry import TelemetryRecord

    if d is None:
        return None
    if not isinstance(d, dict):
        raise FormatError(f"{what}: telemetry must be a JSON object")
    fields = {f.name for f in dataclasses.fields(TelemetryRecord)} - {"timestamp"}
    unknown = sorted(set(d) - fields)
    if unknown:
        raise FormatError(f"{what}: unknown telemetry field(s) {unknown}")
    kw: dict[str, Any] = {}
    for k, v in d.items():
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise FormatError(f"{what}: telemetry field '{k}' must be a finite number, got {v!r}")
        kw[k] = int(v) if k == "frame" else float(v)
    if "t_s" not in kw:
        kw["t_s"] = 0.0
    if "lat" in kw and not -90 <= kw["lat"] <= 90:
        raise FormatError(f"{what}: telemetry field 'lat' out of range: {kw['lat']}")
    if "lon" in kw and not -180 <= kw["lon"] <= 180:
        raise FormatError(f"{what}: telemetry field 'lon' out of range: {kw['lon']}")
    return TelemetryRecord(**kw)


def split_payload(data: bytes, what: str) -> tuple[dict[str, Any], bytes]:
    """``JSON line + \\n + image`` → (header dict, image bytes); FormatError when malformed."""
    nl = data.find(b"\n", 0, MAX_HEADER_BYTES + 1)
    if nl < 0:
        raise FormatError(f"{what}: an OTHER payload must start with one line of JSON (≤ {MAX_HEADER_BYTES} bytes) and '\\n'")
    try:
        header = json.loads(data[:nl].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise FormatError(f"{what}: the header line is not JSON: {e}") from None
    except RecursionError:
        raise FormatError(f"{what}: the header line's JSON is nested too deeply") from None
    except ValueError as e:            # an integer of over 4300 digits, say
        raise FormatError(f"{what}: the header line is JSON this server does not read ({e})") from None
    if not isinstance(header, dict):
        raise FormatError(f"{what}: the header line must be a JSON object")
    return header, data[nl + 1:]


class RegistrationEngine:
    """A Gabriel cognitive engine around a frame registrar (one per engine process).

    ``registrar``: anything with ``register(image, *, name, telemetry) -> Registration``
    (:class:`sitelens.register.pipeline.Registrar`, or a
    :class:`~sitelens.register.track.LiveRegistrar` for video-rate tracking).
    """

    def __init__(self, registrar: Any, *, max_frame_bytes: int = 8 * 1024 * 1024,
                 max_frame_pixels: int = 64_000_000) -> None:
        self.registrar = registrar
        self.max_frame_bytes = max_frame_bytes
        self.max_frame_pixels = max_frame_pixels
        self.frames = 0

    def handle(self, input_frame: Any, client_info: Any) -> Any:
        """Gabriel's ``Engine.handle``: one ``InputFrame`` → ``cognitive_engine.Result``."""
        gabriel_pb2, cognitive_engine = _gabriel()
        t0 = time.perf_counter()
        self.frames += 1
        what = f"gabriel frame {self.frames}"

        def status(code: int, msg: str = "") -> Any:
            return gabriel_pb2.Status(code=code, message=msg)

        try:
            body = self._decode(input_frame, what, gabriel_pb2)
        except SitelensError as e:
            logger.info("%s", e)
            return cognitive_engine.Result(status(gabriel_pb2.StatusCode.WRONG_INPUT_FORMAT, str(e)), None)
        except Exception as e:  # never out of handle: Gabriel's engine loop has no try, its process would end
            logger.exception("%s: decoding failed", what)
            return cognitive_engine.Result(status(gabriel_pb2.StatusCode.WRONG_INPUT_FORMAT,
                                                  f"{what}: not readable ({type(e).__name__}: {e})"), None)
        image, name, telemetry = body
        try:
            reg = self.registrar.register(image, name=name, telemetry=telemetry)
        except SitelensError as e:
            return cognitive_engine.Result(status(gabriel_pb2.StatusCode.WRONG_INPUT_FORMAT, str(e)), None)
        except Exception as e:  # an engine that raises would kill Gabriel's engine process
            logger.exception("registering %s failed", name)
            return cognitive_engine.Result(status(gabriel_pb2.StatusCode.ENGINE_ERROR, f"{type(e).__name__}: {e}"), None)
        out = reg.to_json()
        out["engine_ms"] = round((time.perf_counter() - t0) * 1e3, 3)
        try:
            text = json.dumps(out, allow_nan=False)
        except ValueError as e:   # a NaN/inf in the result: JSON has none
            logger.exception("%s: result not JSON", what)
            return cognitive_engine.Result(status(gabriel_pb2.StatusCode.ENGINE_ERROR, f"result not JSON: {e}"), None)
        return cognitive_engine.Result(status(gabriel_pb2.StatusCode.SUCCESS), text)

    def _decode(self, input_frame: Any, what: str, gabriel_pb2: Any) -> tuple[Any, str, Any]:
        from sitelens.io.images import decode_image

        kind = input_frame.WhichOneof("payload")
        if kind != "byte_payload":
            raise FormatError(f"{what}: expected byte_payload (JPEG/PNG), got {kind or 'no payload'}")
        data = input_frame.byte_payload
        if len(data) > self.max_frame_bytes:
            raise FormatError(f"{what}: {len(data)} bytes is over the {self.max_frame_bytes}-byte frame limit")
        name, telemetry = f"gabriel_{self.frames:06d}", None
        if input_frame.payload_type == gabriel_pb2.PayloadType.OTHER:
            header, data = split_payload(data, what)
            unknown = sorted(set(header) - {"name", "telemetry"})
            if unknown:
                raise FormatError(f"{what}: unknown header field(s) {unknown}")
            if "name" in header:
                name = str(header["name"])[:256]
            telemetry = parse_telemetry(header.get("telemetry"), what)
        elif input_frame.payload_type != gabriel_pb2.PayloadType.IMAGE:
            raise FormatError(f"{what}: payload_type must be IMAGE or OTHER")
        return decode_image(data, what=what, max_pixels=self.max_frame_pixels), name, telemetry


def engine_class() -> type:
    """:class:`RegistrationEngine` as a subclass of ``gabriel_server.cognitive_engine.Engine``."""
    _pb2, cognitive_engine = _gabriel()

    class SitelensEngine(RegistrationEngine, cognitive_engine.Engine):
        pass

    return SitelensEngine


def site_engine_factory(site_dir: str | Path, method: str = "auto", *, track: bool = False,
                        camera: str | Path | None = None) -> Callable[[], Any]:
    """A factory (called in Gabriel's engine process) building the engine for ``site_dir``."""
    site_dir = Path(site_dir)

    def factory() -> Any:
        from sitelens.register.pipeline import Registrar, RegisterConf
        from sitelens.site import Site

        site = Site.open(site_dir)
        intr = None
        if camera is not None:
            from sitelens.geo.camera import Intrinsics

            intr = Intrinsics.from_json(camera)
        base = Registrar(site, RegisterConf(method=method), intrinsics=intr)
        base.warm_up()
        registrar: Any = base
        if track:
            from sitelens.register.track import LiveRegistrar

            registrar = LiveRegistrar(base, drawing_size_m=site.drawing_size_m)
        return engine_class()(registrar)

    return factory


def run_engine(site_dir: str | Path, port: int, *, method: str = "auto", track: bool = False,
               camera: str | Path | None = None, num_tokens: int = 2, input_queue_maxsize: int = 2,
               message_max_size: int = 16 * 1024 * 1024) -> None:
    """Serve ``site_dir``'s registration with Gabriel's ``LocalEngine`` on ``ws://localhost:port`` (blocks)."""
    from sitelens.register.pipeline import Registrar, RegisterConf, check_site_can
    from sitelens.site import Site

    if not 0 < port < 65536:
        raise InputError(f"--port: must lie in 1..65535, got {port}")
    # everything the engine process will do, done here first, so that it fails here with one
    # clear line: in the engine process a missing reference photo was a traceback, and the
    # server kept serving, never answering a frame; a site without what the method needs
    # answered every frame "not ok"
    site = Site.open(site_dir)
    try:
        intr = None
        if camera is not None:
            from sitelens.geo.camera import Intrinsics

            intr = Intrinsics.from_json(camera)
        check_site_can(site, method, camera_given=camera is not None)
        Registrar(site, RegisterConf(method=method), intrinsics=intr).warm_up()
    finally:
        site.close()
    _gabriel()
    from gabriel_server.local_engine import LocalEngine

    check_port_free(port)
    main_pid = os.getpid()
    termed: list[int] = []

    def _stop(signum: int, _frame: Any) -> None:
        # SIGTERM (systemctl stop, docker stop): the server stops like Ctrl-C, so Gabriel ends its
        # engine process (`sitelens gabriel` left it running as an orphan); the forked engine
        # process inherits this handler and, told to stop by Gabriel, just exits
        if os.getpid() != main_pid:
            os._exit(128 + signum)
        termed.append(signum)
        raise KeyboardInterrupt

    before = signal.signal(signal.SIGTERM, _stop)
    try:
        LocalEngine(site_engine_factory(site_dir, method, track=track, camera=camera),
                    input_queue_maxsize=input_queue_maxsize, port=port, num_tokens=num_tokens,
                    engine_id=ENGINE_ID, message_max_size=message_max_size).run()
    except KeyboardInterrupt:
        if termed:                       # said and ended as SIGTERM (143), not as Ctrl-C
            raise Terminated() from None
        raise
    except OSError as e:
        # taken since the check: Gabriel leaves its engine process running, which would keep this
        # one waiting for it at exit
        import multiprocessing
        for child in multiprocessing.active_children():
            child.terminate()
            child.join(5)
        raise InputError(f"--port {port}: cannot serve on localhost ({e.strerror or e})") from e
    finally:
        signal.signal(signal.SIGTERM, before)


def check_port_free(port: int, host: str = "localhost") -> None:
    """InputError unless a server can listen on ``host:port`` on every address it resolves to
    (as Gabriel's websockets server binds it); a port another program holds is refused here."""
    import socket

    for family, kind, proto, _, addr in socket.getaddrinfo(host, port, type=socket.SOCK_STREAM):
        with socket.socket(family, kind, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)   # as asyncio's servers bind
            try:
                s.bind(addr)
            except OSError as e:
                raise InputError(f"--port {port}: already in use on {addr[0]} ({e.strerror or e})") from e


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitelens.server.gabriel_engine",
                                description="serve sitelens registration as a Gabriel cognitive engine (localhost)")
    p.add_argument("site", help="site folder")
    p.add_argument("--port", type=int, default=9099)
    p.add_argument("--method", default="auto", choices=("auto", "features", "fiducial", "gps"))
    p.add_argument("--track", action="store_true", help="KLT tracking between keyframes (one ordered stream)")
    p.add_argument("--camera", help="camera.json intrinsics (for the gps method)")
    p.add_argument("--tokens", type=int, default=2, help="Gabriel flow-control tokens per producer")
    p.add_argument("-v", "--verbose", action="count", default=0)
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(a.verbose, 2), stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        run_engine(a.site, a.port, method=a.method, track=a.track, camera=a.camera, num_tokens=a.tokens)
    except SitelensError as e:
        print(f"sitelens: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Terminated:
        return 143
    return 0


if __name__ == "__main__":
    sys.exit(main())

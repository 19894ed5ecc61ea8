"""Architectural drawings in: raster images, DXF (rendered with ezdxf) and PDF (rendered with pypdfium2).

Every loader returns a :class:`DrawingRaster`: a BGR uint8 image whose pixels relate to drawing
metres by ``px_per_m`` (see :func:`sitelens.geo.homography.pixel_to_drawing`: origin bottom-left,
x right, y up).

* Raster (PNG/JPEG/TIFF/...): read with OpenCV (grey and 16-bit converted to 8-bit BGR, a
  transparent background composited onto white); ``px_per_m`` is the caller's.
* DXF: the modelspace rendered with ezdxf's drawing add-on and its matplotlib backend (no
  PyMuPDF), black lines on white, at exactly ``px_per_m`` pixels per metre. Drawing units come
  from ``$INSUNITS`` (unitless drawings are taken as metres, with a warning). The extents'
  minimum corner lies at the centre of the raster's bottom-left pixel; ``origin_m`` is the
  drawing point that :func:`~sitelens.geo.homography.pixel_to_drawing` puts at (0, 0), which
  (y = 0 half a pixel below the bottom row) is one pixel below the extents' minimum.
* PDF: one page (``page``, default the first) rendered at ``dpi`` (default 150); ``px_per_m`` is
  the caller's statement of how many rendered pixels make one drawing metre (it depends on the
  sheet's scale, which a PDF does not record).
"""
from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sitelens.errors import FormatError, InputError

logger = logging.getLogger(__name__)

MAX_SIDE_PX = 20000
RASTER_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp"}


@dataclass(frozen=True)
class DrawingRaster:
    """A drawing as pixels.

    ``image``: (H, W, 3) uint8 BGR; ``px_per_m``: pixels per drawing metre; ``source``: the file;
    ``origin_m``: (x, y) in the source's own coordinates (metres) of the point that
    ``pixel_to_drawing`` maps to (0, 0): for a DXF its extents' minimum x, and its minimum y less
    one pixel; (0, 0) for rasters and PDFs.
    """

    image: np.ndarray
    px_per_m: float
    source: str
    origin_m: tuple[float, float] = (0.0, 0.0)

    @property
    def size_m(self) -> tuple[float, float]:
        """(width, height) of the raster in drawing metres."""
        h, w = self.image.shape[:2]
        return w / self.px_per_m, h / self.px_per_m


def _kind(p: Path) -> str:
    with p.open("rb") as f:
        head = f.read(2048)
    if head.startswith(b"%PDF"):
        return "pdf"
    suffix = p.suffix.lower()
    if suffix == ".dxf":
        return "dxf"
    if suffix == ".pdf":
        return "pdf"
    text = head.lstrip().decode("latin-1", errors="replace")
    if text.startswith("0") and "SECTION" in text[:64]:
        return "dxf"
    if head.startswith(b"AutoCAD Binary DXF"):
        return "dxf"
    return "raster"


def load_drawing(path: str | os.PathLike[str], px_per_m: float, *, page: int = 0, dpi: float = 150.0) -> DrawingRaster:
    """Load a raster, DXF or PDF drawing (decided by content, then suffix) as a :class:`DrawingRaster`.

    ``px_per_m``: pixels per drawing metre (the DXF is rendered at it; for rasters and PDFs it is
    the caller's scale). ``page`` (0-based) and ``dpi`` apply to PDFs. Raises :class:`InputError`
    for a bad ``px_per_m``/``page``/``dpi`` and :class:`FormatError` for an unreadable file.
    """
    p = Path(path)
    if not (isinstance(px_per_m, (int, float)) and math.isfinite(px_per_m) and px_per_m > 0):
        raise InputError(f"--px-per-m: must be a positive number, got {px_per_m}")
    if p.is_dir():
        raise FormatError(f"{p}: a folder, not a drawing file (PNG/JPEG, PDF or DXF)")
    if not p.is_file():
        raise FormatError(f"{p}: drawing file does not exist")
    try:
        kind = _kind(p)
    except OSError as e:
        raise FormatError(f"{p}: cannot read drawing: {e.strerror or e}") from None
    if kind == "dxf":
        return _drawn(_load_dxf(p, float(px_per_m)), p, "(entities only on layers switched off or frozen?)")
    if kind == "pdf":
        return _drawn(_load_pdf(p, float(px_per_m), page, dpi), p, f"(page {page} is empty?)")
    return _drawn(_load_raster(p, float(px_per_m)), p, "")


#: the shortest side (px) a drawing may have: frames are registered onto it
MIN_DRAWING_SIDE_PX = 16


def _drawn(r: DrawingRaster, p: Path, hint: str) -> DrawingRaster:
    """The raster, unless nothing can be registered onto it: FormatError naming the file for one
    of one colour (a DXF whose entities are all on a layer switched off, a blank PDF page) or
    with a side under ``MIN_DRAWING_SIDE_PX`` (a DXF of one line: 501 × 1 px)."""
    h, w = r.image.shape[:2]
    if min(h, w) < MIN_DRAWING_SIDE_PX:
        raise FormatError(f"{p}: the drawing is {w} × {h} px at {r.px_per_m:g} px/m; a drawing needs at least "
                          f"{MIN_DRAWING_SIDE_PX} px each way (a larger --px-per-m, or a drawing of an area)")
    if int(r.image.max()) - int(r.image.min()) < 8:
        raise FormatError(f"{p}: the drawing renders blank (one colour all over) {hint}".rstrip())
    return r


def _load_raster(p: Path, px_per_m: float) -> DrawingRaster:
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)  # grey, 16-bit, EXIF orientation: OpenCV's conversion to 8-bit BGR
    if img is None or img.size == 0:
        raise FormatError(f"{p}: not a readable image (PNG, JPEG, TIFF, ...), DXF or PDF drawing")
    if _may_have_alpha(p):  # IMREAD_COLOR drops alpha: a transparent background would read as black
        full = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if full is not None and full.ndim == 3 and full.shape[2] in (2, 4) and full.shape[:2] == img.shape[:2]:
            img = _on_white(img, full[:, :, -1])
    return DrawingRaster(image=img, px_per_m=float(px_per_m), source=str(p))


def _may_have_alpha(p: Path) -> bool:
    """Whether the raster file can hold an alpha channel: a PNG says so in its header (colour type
    4 or 6, or a ``tRNS`` chunk), a JPEG never does; other formats are decoded to find out."""
    try:
        with p.open("rb") as f:
            head = f.read(8)
            if head[:3] == b"\xff\xd8\xff":
                return False
            if head != b"\x89PNG\r\n\x1a\n":
                return True
            while len(chunk := f.read(8)) == 8:  # chunks before the image data: IHDR, PLTE, tRNS, ...
                n, kind = int.from_bytes(chunk[:4], "big"), chunk[4:]
                if kind == b"IHDR":
                    if f.read(13)[9:10] in (b"\x04", b"\x06"):  # grey + alpha, RGB + alpha
                        return True
                    n -= 13
                elif kind in (b"tRNS", b"IDAT", b"IEND"):
                    return kind == b"tRNS"
                f.seek(n + 4, os.SEEK_CUR)  # the chunk's data and CRC
    except OSError:
        return True
    return True


def _on_white(bgr: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Composite ``bgr`` (H, W, 3) uint8 onto white by ``alpha`` (H, W; 0 transparent, dtype's max opaque).

    A CAD export with a transparent background thus reads as lines on white paper, not on black.
    """
    full = float(np.iinfo(alpha.dtype).max) if np.issubdtype(alpha.dtype, np.integer) else 1.0
    a = np.clip(alpha.astype(np.float32) / full, 0.0, 1.0)[:, :, None]
    out = bgr.astype(np.float32) * a + 255.0 * (1.0 - a)
    return np.ascontiguousarray(np.rint(out).astype(np.uint8))


#: metres per drawing unit of the $INSUNITS codes ezdxf names but gives no factor for:
#: microinches, mils, and the US survey foot, inch, yard and mile (1 US survey foot = 1200/3937 m)
_INSUNITS_M = {8: 2.54e-8, 9: 2.54e-5, 21: 1200.0 / 3937.0, 22: 100.0 / 3937.0, 23: 3600.0 / 3937.0,
               24: 6336000.0 / 3937.0}


def _load_dxf(p: Path, px_per_m: float) -> DrawingRaster:
    import ezdxf
    import ezdxf.bbox
    import ezdxf.units

    try:
        doc = ezdxf.readfile(str(p))
    except StopIteration:      # ezdxf's tag reader ran off the end of a file cut short
        raise FormatError(f"{p}: not a readable DXF drawing: it ends inside a section (truncated?)") from None
    except (OSError, ezdxf.DXFError, UnicodeDecodeError, ValueError) as e:
        raise FormatError(f"{p}: not a readable DXF drawing: {e}") from None
    msp = doc.modelspace()
    units = int(doc.header.get("$INSUNITS", 0) or 0)
    if units == 0:
        logger.warning("%s: the drawing has no units ($INSUNITS unset or 0); taking drawing units as metres", p)
        to_m = 1.0
    elif units in _INSUNITS_M:
        to_m = _INSUNITS_M[units]
    else:
        try:
            to_m = float(ezdxf.units.conversion_factor(units, ezdxf.units.M))
        except (KeyError, ValueError, TypeError):
            raise FormatError(f"{p}: field '$INSUNITS': unknown drawing unit code {units}") from None
        if not (math.isfinite(to_m) and to_m > 0):  # e.g. angular or parsec-like codes
            raise FormatError(f"{p}: field '$INSUNITS': unit code {units} is not a length unit")
    ext = ezdxf.bbox.extents(msp)
    if not ext.has_data:
        raise FormatError(f"{p}: the DXF modelspace is empty (no entities with extents)")
    x0, y0 = float(ext.extmin.x), float(ext.extmin.y)
    w_m, h_m = (float(ext.extmax.x) - x0) * to_m, (float(ext.extmax.y) - y0) * to_m
    # the extents' minimum corner at the centre of the bottom-left pixel, and their maximum within
    # the last column and the top row (half a pixel past its centre at most); pixel_to_drawing puts
    # y = 0 half a pixel below the bottom row, so the raster's origin (its drawing (0, 0)) lies one
    # pixel below the extents
    W, H = math.floor(w_m * px_per_m + 0.5 + 1e-9) + 1, math.floor(h_m * px_per_m + 0.5 + 1e-9) + 1
    if max(W, H) > MAX_SIDE_PX:
        raise InputError(f"{p}: at {px_per_m} px/m the {w_m:.1f} × {h_m:.1f} m drawing would be {W} × {H} px "
                         f"(limit {MAX_SIDE_PX}); lower --px-per-m")
    import matplotlib

    with matplotlib.rc_context({"path.snap": False}):  # no snapping to pixel centres: keep the exact scale
        img = _render_dxf(doc, msp, x0, y0, W, H, px_per_m * to_m)
    if img.shape[:2] != (H, W):
        raise FormatError(f"{p}: the DXF renderer produced {img.shape[1]} × {img.shape[0]} px, expected {W} × {H}")
    logger.info("%s: DXF %s, units ×%g m, %.2f × %.2f m → %d × %d px", p, doc.dxfversion, to_m, w_m, h_m, W, H)
    return DrawingRaster(image=img, px_per_m=px_per_m, source=str(p), origin_m=(x0 * to_m, y0 * to_m - 1.0 / px_per_m))


def _render_dxf(doc, msp, x0: float, y0: float, W: int, H: int, px_per_unit: float) -> np.ndarray:
    """Render the modelspace with (x0, y0) (drawing units) at the centre of the bottom-left pixel."""
    from ezdxf.addons.drawing import Frontend, RenderContext
    from ezdxf.addons.drawing.config import BackgroundPolicy, ColorPolicy, Configuration
    from ezdxf.addons.drawing.matplotlib import MatplotlibBackend
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    dpi = 100.0
    fig = Figure(figsize=(W / dpi, H / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    cfg = Configuration(background_policy=BackgroundPolicy.WHITE, color_policy=ColorPolicy.BLACK)
    backend = MatplotlibBackend(ax, adjust_figure=False)
    Frontend(RenderContext(doc), backend, config=cfg).draw_layout(msp, finalize=True)
    # exact scale, W px over W / s drawing units, (x0, y0) at the centre of the bottom-left
    # pixel: column u's centre at x0 + u / s, row v's at y0 + (H − 1 − v) / s, the image's outer
    # edges half a pixel beyond (u = −0.5 … W − 0.5, v = −0.5 … H − 0.5)
    ax.set_aspect("auto")
    ax.set_xlim(x0 - 0.5 / px_per_unit, x0 + (W - 0.5) / px_per_unit)
    ax.set_ylim(y0 - 0.5 / px_per_unit, y0 + (H - 0.5) / px_per_unit)
    ax.set_axis_off()
    fig.set_facecolor("white")
    ax.set_facecolor("white")
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    return np.ascontiguousarray(rgba[:, :, 2::-1])


def _load_pdf(p: Path, px_per_m: float, page: int, dpi: float) -> DrawingRaster:
    import pypdfium2 as pdfium

    if not (math.isfinite(dpi) and 10 <= dpi <= 1200):
        raise InputError(f"--dpi: must lie in [10, 1200], got {dpi}")
    try:
        pdf = pdfium.PdfDocument(str(p))
    except pdfium.PdfiumError as e:
        raise FormatError(f"{p}: not a readable PDF: {e}") from None
    try:
        n = len(pdf)
        if not 0 <= page < n:
            raise InputError(f"{p}: --page {page} does not exist (the PDF has {n} page(s), numbered from 0)")
        pg = pdf[page]
        w_pt, h_pt = pg.get_size()
        scale = dpi / 72.0
        if max(w_pt, h_pt) * scale > MAX_SIDE_PX:
            raise InputError(f"{p}: page {page} at {dpi} dpi would exceed {MAX_SIDE_PX} px; lower --dpi")
        pil = pg.render(scale=scale).to_pil().convert("RGB")
    finally:
        pdf.close()
    img = np.ascontiguousarray(np.asarray(pil)[:, :, ::-1])
    logger.info("%s: PDF page %d rendered at %g dpi → %d × %d px", p, page, dpi, img.shape[1], img.shape[0])
    return DrawingRaster(image=img, px_per_m=px_per_m, source=str(p))

import logging
import os
from pathlib import Path

import cv2
import ezdxf
import numpy as np
import pytest

from sitelens.errors import FormatError, InputError
from sitelens.geo.homography import drawing_to_pixel, pixel_to_drawing
from sitelens.io.drawing import load_drawing

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "dxf"
DATA = Path(os.environ.get("SITELENS_DATA", Path(__file__).resolve().parents[3] / "shared" / "data")) / "dxf_ezdxf"


def dark(img: np.ndarray) -> np.ndarray:
    return img.min(axis=2) < 160


def test_raster_png_and_unreadable(tmp_path):
    img = np.full((40, 60, 3), 255, np.uint8)
    img[10:20, 5:15] = (0, 0, 255)
    cv2.imwrite(str(tmp_path / "d.png"), img)
    d = load_drawing(tmp_path / "d.png", 20.0)
    assert d.image.shape == (40, 60, 3) and d.image.dtype == np.uint8 and d.px_per_m == 20.0
    assert tuple(d.image[15, 10]) == (0, 0, 255) and d.size_m == (3.0, 2.0)
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(FormatError, match="bad.png"):
        load_drawing(tmp_path / "bad.png", 20.0)
    with pytest.raises(FormatError, match="does not exist"):
        load_drawing(tmp_path / "none.png", 20.0)
    with pytest.raises(InputError, match="px-per-m"):
        load_drawing(tmp_path / "d.png", 0.0)


def test_dxf_is_rendered_at_the_exact_scale(tmp_path):
    doc = ezdxf.new()
    doc.header["$INSUNITS"] = 4  # millimetres
    msp = doc.modelspace()
    msp.add_lwpolyline([(1000, 2000), (5000, 2000), (5000, 4000), (1000, 4000)], close=True)
    msp.add_line((2000, 2000), (2000, 4000))
    msp.add_line((1000, 3000), (5000, 3000), dxfattribs={"color": 1})  # red: rendered black
    p = tmp_path / "plan.dxf"
    doc.saveas(p)
    d = load_drawing(p, 50.0)  # 4 m × 2 m at 50 px/m
    assert d.origin_m == pytest.approx((1.0, 2.0 - 0.02))     # y = 0 lies half a pixel below the bottom row
    assert d.image.shape[:2] == (101, 201)
    img = d.image
    assert tuple(img[5, 150]) == (255, 255, 255)  # white background
    m = dark(img)
    # the line at x = 2 m (1 m from the left edge) is at u = 50 px; y = 3 m at v = H − 50
    cols = np.where(m[25])[0]
    assert any(abs(c - 50) <= 1 for c in cols) and cols.min() <= 1 and cols.max() >= 199
    rows = np.where(m[:, 100])[0]
    assert any(abs(r - (101 - 51)) <= 1 for r in rows) and rows.min() <= 1 and rows.max() >= 99
    assert img[m].max() < 160 and np.all(img[m][:, 0] == img[m][:, 2])  # black, not red


def test_unitless_r12_dxf_warns_and_uses_metres(caplog):
    with caplog.at_level(logging.WARNING, logger="sitelens.io.drawing"):
        d = load_drawing(FIXTURES / "POLI-ALL210_12.DXF", 10.0)
    assert any("no units" in m for m in caplog.messages)
    # ezdxf extents of this file: (-6, -11) .. (20.38, 13) drawing units
    assert d.origin_m == pytest.approx((-6.0, -11.0 - 0.1))
    assert d.image.shape[:2] == (24 * 10 + 1, 264 + 1)   # 263.8 px wide: its last line within column 264
    assert 0.01 < dark(d.image).mean() < 0.5


@pytest.mark.skipif(not (DATA / "houses_of_parliament_georeferenced.dxf").is_file(), reason="shared dxf_ezdxf data not present")
def test_real_georeferenced_dxf_vertices_land_on_dark_pixels():
    path = DATA / "houses_of_parliament_georeferenced.dxf"
    d = load_drawing(path, 4.0)
    poly = next(iter(ezdxf.readfile(path).modelspace().query("LWPOLYLINE")))
    xy_m = np.array([(x, y) for x, y, *_ in poly.get_points()]) * 0.0254 - np.array(d.origin_m)  # inches
    assert d.size_m[0] == pytest.approx(235.23, abs=0.3) and d.size_m[1] == pytest.approx(283.8, abs=0.3)
    px = drawing_to_pixel(xy_m, 4.0, d.image.shape[0])
    m = dark(d.image)
    for u, v in px:
        win = m[max(0, int(v) - 2):int(v) + 3, max(0, int(u) - 2):int(u) + 3]
        assert win.any(), (u, v)


def test_a_folder_for_a_drawing(tmp_path):
    with pytest.raises(FormatError, match="a folder, not a drawing file"):
        load_drawing(tmp_path, 10.0)


def test_bad_dxf(tmp_path):
    p = tmp_path / "x.dxf"
    p.write_text("0\nSECTION\n2\nHEADER\n0\nENDSEC\n0\nSECTION\n2\nENTITIES\n0\nLINE\n8\n0\n10\nabc\n")
    with pytest.raises(FormatError, match="x.dxf"):
        load_drawing(p, 10.0)
    doc = ezdxf.new()
    doc.saveas(p)
    with pytest.raises(FormatError, match="empty"):
        load_drawing(p, 10.0)
    doc = ezdxf.new()
    doc.header["$INSUNITS"] = 6
    doc.modelspace().add_line((0, 0), (5000, 10))
    doc.saveas(p)
    with pytest.raises(InputError, match="lower --px-per-m"):
        load_drawing(p, 10.0)


def test_pdf_page_rendered_at_dpi(tmp_path):
    from matplotlib.backends.backend_pdf import PdfPages
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    p = tmp_path / "sheet.pdf"
    with PdfPages(p) as pdf:
        for k in range(2):
            fig = Figure(figsize=(4, 3))  # inches
            ax = fig.add_axes((0, 0, 1, 1))
            ax.set_xlim(0, 4)
            ax.set_ylim(0, 3)
            ax.set_axis_off()
            ax.add_patch(Rectangle((1 + k, 1), 1, 1, color="black"))
            pdf.savefig(fig)
    d = load_drawing(p, 80.0, dpi=100)
    assert d.image.shape == (300, 400, 3) and d.px_per_m == 80.0 and d.origin_m == (0.0, 0.0)
    m = dark(d.image)
    ys, xs = np.where(m)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == pytest.approx((100, 199, 100, 199), abs=1.5)
    d2 = load_drawing(p, 80.0, page=1, dpi=50)
    ys, xs = np.where(dark(d2.image))
    assert d2.image.shape == (150, 200, 3) and xs.min() == pytest.approx(100, abs=1.5)
    with pytest.raises(InputError, match="page 2"):
        load_drawing(p, 80.0, page=2)
    (tmp_path / "bad.pdf").write_bytes(b"%PDF-1.4 truncated")
    with pytest.raises(FormatError, match="bad.pdf"):
        load_drawing(tmp_path / "bad.pdf", 80.0)


def test_dxf_lines_land_where_pixel_to_drawing_puts_them(tmp_path):
    """A line's ink centroid, through pixel_to_drawing and origin_m, is the line's drawing position
    to a small fraction of a pixel (it was half a pixel off, 1 cm at 50 px/m, in x and in y)."""
    doc = ezdxf.new()
    doc.header["$INSUNITS"] = 6  # metres
    msp = doc.modelspace()
    msp.add_lwpolyline([(0, 0), (10, 0), (10, 6), (0, 6)], close=True)
    msp.add_line((3, 0), (3, 6))
    msp.add_line((0, 2), (10, 2))
    p = tmp_path / "t.dxf"
    doc.saveas(p)
    d = load_drawing(p, 50.0)
    ink = 255.0 - d.image[..., 0].astype(float)
    H = ink.shape[0]
    cols = np.arange(100, 200)
    u = float((ink[H // 3, cols] * cols).sum() / ink[H // 3, cols].sum())
    rows = np.arange(150, 250)
    v = float((ink[rows, 237] * rows).sum() / ink[rows, 237].sum())
    x = pixel_to_drawing([[u, 0]], 50.0, H)[0, 0] + d.origin_m[0]
    y = pixel_to_drawing([[0, v]], 50.0, H)[0, 1] + d.origin_m[1]
    assert x == pytest.approx(3.0, abs=0.002) and y == pytest.approx(2.0, abs=0.002)
    # the extents' edges are inside the raster: the bottom line on the last row, the top on the first
    assert ink[-1, 100:400].mean() > 100 and ink[0, 100:400].mean() > 100


def test_dxf_in_us_survey_feet_is_scaled(tmp_path):
    """$INSUNITS 21 (US survey feet), which ezdxf names but gives no factor for, was refused as
    an unknown unit: a 100 ft line is 30.48006 m."""
    doc = ezdxf.new()
    doc.header["$INSUNITS"] = 21
    doc.modelspace().add_line((0, 0), (100, 0))
    doc.modelspace().add_line((0, 0), (0, 50))
    p = tmp_path / "survey_ft.dxf"
    doc.saveas(p)
    d = load_drawing(p, 10.0)
    assert d.image.shape[1] == round(100 * 1200 / 3937 * 10) + 1     # 304.8006 m at 10 px/m
    assert d.image.shape[0] == round(50 * 1200 / 3937 * 10) + 1


def test_dxf_cut_short_in_its_header_is_a_format_error(tmp_path):
    """ezdxf raises StopIteration on a file that ends inside its HEADER section; it escaped as
    a traceback."""
    doc = ezdxf.new()
    doc.modelspace().add_line((0, 0), (10, 5))
    whole = tmp_path / "whole.dxf"
    doc.saveas(whole)
    cut = tmp_path / "cut.dxf"
    cut.write_bytes(whole.read_bytes()[:3000])
    with pytest.raises(FormatError, match=r"cut\.dxf: not a readable DXF drawing: it ends inside a section"):
        load_drawing(cut, 10.0)

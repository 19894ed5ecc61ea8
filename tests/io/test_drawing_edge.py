"""Edge cases of raster drawings: transparency, grey and 16-bit images."""
import cv2
import numpy as np
from PIL import Image

from sitelens.io.drawing import load_drawing


def test_transparent_png_reads_as_black_lines_on_white(tmp_path):
    img = np.zeros((200, 300, 4), np.uint8)  # transparent background (0, 0, 0, 0), as CAD exports write it
    cv2.line(img, (10, 10), (290, 190), (0, 0, 0, 255), 3)
    img[5, 5] = (0, 0, 255, 128)  # half-transparent red
    cv2.imwrite(str(tmp_path / "d.png"), img)
    d = load_drawing(tmp_path / "d.png", 50.0)
    assert d.image.shape == (200, 300, 3) and d.image.dtype == np.uint8
    assert tuple(d.image[100, 20]) == (255, 255, 255)  # background: white, not black
    assert tuple(d.image[100, 150]) == (0, 0, 0)  # the line stays black
    assert tuple(d.image[5, 5]) == (127, 127, 255)
    assert 0.005 < (d.image.min(axis=2) < 128).mean() < 0.05


def test_grey_alpha_and_16_bit_alpha_pngs_are_composited_onto_white(tmp_path):
    la = np.zeros((20, 30, 2), np.uint8)
    la[:, :, 0] = 40
    la[5:10, :, 1] = 255  # an opaque dark-grey band, transparent elsewhere
    Image.fromarray(la, "LA").save(tmp_path / "la.png")
    d = load_drawing(tmp_path / "la.png", 10.0)
    assert d.image.shape == (20, 30, 3)
    assert tuple(d.image[7, 3]) == (40, 40, 40) and tuple(d.image[15, 3]) == (255, 255, 255)

    pal = Image.new("P", (30, 20), 1)
    pal.putpalette([0, 0, 0, 255, 0, 0] + [0] * 762)
    pal.paste(0, (0, 0, 30, 5))  # index 0 (black) opaque on top, index 1 (red) transparent below
    pal.save(tmp_path / "pal.png", transparency=1)
    d = load_drawing(tmp_path / "pal.png", 10.0)
    assert tuple(d.image[2, 3]) == (0, 0, 0) and tuple(d.image[15, 3]) == (255, 255, 255)

    rgba16 = np.zeros((20, 30, 4), np.uint16)
    rgba16[:10, :, 3] = 65535  # opaque black top half, transparent bottom half
    cv2.imwrite(str(tmp_path / "a16.png"), rgba16)
    d = load_drawing(tmp_path / "a16.png", 10.0)
    assert d.image.dtype == np.uint8 and tuple(d.image[5, 5]) == (0, 0, 0) and tuple(d.image[15, 5]) == (255, 255, 255)


def test_grey_and_16_bit_without_alpha_read_as_before(tmp_path):
    grey16 = (np.arange(20 * 30, dtype=np.uint16).reshape(20, 30) * 100)
    cv2.imwrite(str(tmp_path / "g16.png"), grey16)
    grey = np.tile(np.arange(30, dtype=np.uint8) * 8, (20, 1))
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    for name in ("g16.png", "g.png"):
        d = load_drawing(tmp_path / name, 10.0)
        assert d.image.shape == (20, 30, 3) and d.image.dtype == np.uint8
        assert np.array_equal(d.image, cv2.imread(str(tmp_path / name), cv2.IMREAD_COLOR))


def test_a_drawing_with_nothing_to_register_onto_is_refused(tmp_path):
    """A DXF whose only line is on a layer switched off rendered all white; a DXF of one line
    gave a 501 × 1 px drawing, and a point 1 × 1; a blank page or raster: each was a site."""
    import ezdxf
    import pytest

    from sitelens.errors import FormatError

    doc = ezdxf.new()
    doc.layers.add("OFF").off()
    doc.modelspace().add_lwpolyline([(0, 0), (10, 0), (10, 5), (0, 5)], close=True, dxfattribs={"layer": "OFF"})
    doc.saveas(tmp_path / "hidden.dxf")
    with pytest.raises(FormatError, match=r"hidden.dxf: the drawing renders blank .*switched off or frozen"):
        load_drawing(tmp_path / "hidden.dxf", 50)
    doc = ezdxf.new()
    doc.modelspace().add_line((0, 0), (10, 0))
    doc.saveas(tmp_path / "line.dxf")
    with pytest.raises(FormatError, match=r"line.dxf: the drawing is 501 × 1 px at 50 px/m; a drawing needs at least 16"):
        load_drawing(tmp_path / "line.dxf", 50)
    cv2.imwrite(str(tmp_path / "white.png"), np.full((200, 300, 3), 255, np.uint8))
    with pytest.raises(FormatError, match=r"white.png: the drawing renders blank"):
        load_drawing(tmp_path / "white.png", 50)

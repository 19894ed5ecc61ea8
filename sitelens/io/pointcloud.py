"""Point clouds in: LAS/LAZ (laspy; LAZ through lazrs) and PLY (Open3D), converted to metres.

Coordinates keep their CRS (e.g. UTM, state plane) but are scaled to metres: the horizontal
unit comes from the file's CRS (``header.parse_crs()``; US survey feet → 1200/3937 m), the
vertical unit from its vertical CRS when there is one, else from its GeoKey VerticalUnits
when it has that key, else the horizontal linear unit. A
geographic CRS (degrees) is refused: it has no linear unit to scale by. A file without a CRS
is taken to be in metres. ``origin_m`` is a round local origin that callers subtract to keep
float precision.
"""
from __future__ import annotations

import logging
import mmap
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitelens.errors import FormatError, InputError

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PointCloud:
    """``xyz_m``: (N, 3) metres in the file's CRS axes; ``crs``: its name or None;
    ``unit_to_m``: (horizontal, vertical) metres per file unit; ``origin_m``: (3,) local origin;
    ``classification``: (N,) LAS classes or None; ``withheld``: (N,) bool, the LAS withheld
    flag (a point to be left out of processing), or None."""

    xyz_m: np.ndarray
    origin_m: np.ndarray
    crs: str | None
    unit_to_m: tuple[float, float]
    classification: np.ndarray | None = None
    withheld: np.ndarray | None = None


def _units(crs) -> tuple[float, float]:
    """(horizontal, vertical) metres per unit of a LAS file's CRS (``sitelens.geo.earth``)."""
    from sitelens.geo.earth import horizontal_crs, vertical_unit_m

    try:
        h = float(horizontal_crs(crs).axis_info[0].unit_conversion_factor)
    except (IndexError, AttributeError):
        h = 1.0
    return h, vertical_unit_m(crs)


#: EPSG linear units a LAS file's GeoTIFF keys may name, in metres
_EPSG_UNIT_M = {9001: 1.0, 9002: 0.3048, 9003: 1200.0 / 3937.0, 9030: 1852.0, 9036: 1000.0}
_PROJ_LINEAR_UNITS, _VERTICAL_UNITS = 3076, 4099      # GeoKeys (GeoTIFF 1.0)


def _geo_keys(las) -> dict[int, int]:
    """The short (in-key) values of the file's GeoKey directory, by key id."""
    keys = {}
    for vlr in las.header.vlrs:
        for k in getattr(vlr, "geo_keys", None) or ():
            if k.tiff_tag_location == 0:             # the value is held in the key itself
                keys[int(k.id)] = int(k.value_offset)
    return keys


def _unit_of_key(keys: dict[int, int], key: int, path: Path) -> float:
    """Metres per unit of the GeoKey's EPSG unit code. InputError for a code that is not a
    known length: guessing metres would scale every coordinate wrongly."""
    code = keys[key]
    if code not in _EPSG_UNIT_M:
        raise InputError(f"{path}: GeoKey {key} names unit EPSG:{code}, which sitelens does not know as a "
                         "length; reproject the cloud to metres or feet first")
    return _EPSG_UNIT_M[code]


def _geokey_units(las, path: Path) -> tuple[float, float] | None:
    """(horizontal, vertical) metres per unit from the GeoKey directory (ProjLinearUnits,
    VerticalUnits, the vertical one defaulting to the horizontal) of a file whose CRS laspy
    cannot build (user-defined projections); None without such keys; InputError for a unit
    code that is not a known length (``_unit_of_key``)."""
    keys = _geo_keys(las)
    if _PROJ_LINEAR_UNITS not in keys:
        return None
    vertical = _VERTICAL_UNITS if keys.get(_VERTICAL_UNITS) else _PROJ_LINEAR_UNITS
    return _unit_of_key(keys, _PROJ_LINEAR_UNITS, path), _unit_of_key(keys, vertical, path)


def _las_read_errors() -> tuple[type[BaseException], ...]:
    """What laspy raises on a damaged file: its own errors, OSError, ValueError, and the LAZ
    backend's (``lazrs.LazrsError`` on a truncated .laz, a RuntimeError)."""
    import laspy

    errors: tuple[type[BaseException], ...] = (laspy.errors.LaspyException, OSError, ValueError)
    try:
        import lazrs
    except ImportError:  # pragma: no cover - lazrs comes with the laz extra
        return errors
    return errors + (lazrs.LazrsError,)


def _no_errors(record: logging.LogRecord) -> bool:
    """A logging filter passing what is below ERROR."""
    return record.levelno < logging.ERROR


def read_las(path: Path) -> PointCloud:
    """Read a LAS/LAZ cloud in metres (see the module docstring). FormatError for a file laspy
    cannot read (a truncated .laz included); InputError for an empty one or a geographic CRS."""
    import laspy

    reader_log = logging.getLogger("laspy.lasreader")
    reader_log.addFilter(_no_errors)   # laspy logs a damaged .laz's error before raising it: said once, below
    try:
        las = laspy.read(str(path))
    except _las_read_errors() as e:
        raise FormatError(f"{path}: not a readable LAS/LAZ file ({e})") from None
    finally:
        reader_log.removeFilter(_no_errors)
    if len(las.points) < las.header.point_count:   # laspy logs a short read (filtered above) and goes on
        raise FormatError(f"{path}: truncated: holds {len(las.points)} of the {las.header.point_count} points "
                          "its header gives")
    if len(las.points) == 0:
        raise InputError(f"{path}: the point cloud is empty")
    crs = None
    try:
        crs = las.header.parse_crs()
    except Exception as e:  # laspy raises several types for odd VLRs; the cloud is still usable
        logger.warning("%s: CRS not readable (%s); assuming metres", path, e)
    if crs is not None:
        from sitelens.geo.earth import horizontal_crs

        if horizontal_crs(crs).is_geographic:   # degrees: no metres per unit to scale x and y by
            raise InputError(f"{path}: CRS {horizontal_crs(crs).name} is geographic (degrees); reproject it to a "
                             "projected CRS in metres or feet")
        h, v = _units(crs)
        keys = _geo_keys(las)
        # laspy builds the CRS from the horizontal GeoKeys alone: the heights' unit is then the
        # VerticalUnits key's where the file gives one (a UTM cloud with heights in feet)
        if not crs.is_compound and keys.get(_VERTICAL_UNITS):
            v = _unit_of_key(keys, _VERTICAL_UNITS, path)
    elif (keyed := _geokey_units(las, path)) is not None:
        h, v = keyed
        logger.warning("%s: a CRS sitelens cannot read whole; its GeoKeys give units of %g m (horizontal) and "
                       "%g m (vertical)", path, h, v)
    else:
        h, v = 1.0, 1.0
        logger.warning("%s: no CRS; assuming metres", path)
    xyz = np.column_stack([np.asarray(las.x) * h, np.asarray(las.y) * h, np.asarray(las.z) * v])
    dims = set(las.point_format.dimension_names)
    cls = np.asarray(las.classification) if "classification" in dims else None
    held = np.asarray(las.withheld, bool) if "withheld" in dims else None
    return PointCloud(xyz, np.floor(xyz.min(0)), crs.name if crs is not None else None, (h, v), cls, held)


#: bytes of a PLY property of each type
_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "float": 4, "int32": 4, "uint32": 4, "float32": 4, "double": 8, "float64": 8}
#: the longest PLY header read (bytes)
_PLY_MAX_HEADER = 1 << 20

#: the line that ends a PLY header: ``end_header`` alone on it (a comment that holds the word does not)
_PLY_END_HEADER = re.compile(rb"(?m)^end_header[ \t]*\r?$")


def ply_header_size(head: bytes) -> tuple[int, int] | None:
    """(where the ``end_header`` line begins, bytes up to and including its newline) in ``head``,
    the first bytes of a PLY file; None where no line is ``end_header``."""
    m = _PLY_END_HEADER.search(head)
    if m is None:
        return None
    return m.start(), min(len(head), m.end() + 1)


# classes of the bytes of an ASCII PLY body, for what a decimal number may hold
_WS, _DIGIT, _SIGN, _DOT, _EXP, _OTHER = range(6)
_BYTE_CLASS = np.full(256, _OTHER, np.uint8)
_BYTE_CLASS[list(b" \t\n\r\v\f")] = _WS
_BYTE_CLASS[list(b"0123456789")] = _DIGIT
_BYTE_CLASS[list(b"+-")] = _SIGN
_BYTE_CLASS[ord(".")] = _DOT
_BYTE_CLASS[list(b"eE")] = _EXP


def _neighbour_rules() -> np.ndarray:
    """(6 · 65536,) bool: whether a byte of class k may stand between the bytes p and q, at
    [k · 65536 + p · 256 + q], in a decimal number (strtod's, less hex, inf and nan): whitespace
    anywhere; a sign that begins the value (a digit or a dot after it) or its exponent (a digit
    after it); a dot after a digit (then a digit, an exponent or the value's end), or at the
    value's start, after its sign or not, with a digit after it; an exponent after the
    mantissa's digit or dot, with a digit or a sign after it; digits anywhere; nothing else."""
    p = _BYTE_CLASS[:, None]
    q = _BYTE_CLASS[None, :]
    ok = np.zeros((6, 256, 256), bool)
    ok[_WS] = True
    ok[_DIGIT] = True
    ok[_SIGN] = ((p == _WS) & ((q == _DIGIT) | (q == _DOT))) | ((p == _EXP) & (q == _DIGIT))
    ok[_DOT] = (((p == _DIGIT) & ((q == _DIGIT) | (q == _EXP) | (q == _WS)))
                | (((p == _WS) | (p == _SIGN)) & (q == _DIGIT)))
    ok[_EXP] = ((p == _DIGIT) | (p == _DOT)) & ((q == _DIGIT) | (q == _SIGN))
    return ok.reshape(-1)


_NEIGHBOURS_OK = _neighbour_rules()


@dataclass(frozen=True)
class PlyAsciiRows:
    """Rows of an ASCII PLY body: its first ``n`` lines that hold anything, after ``skip`` such
    lines (rply, Open3D's reader, reads values, not lines: a blank line is nothing to it).

    ``counts``: (R,) values in each row (R ≤ n); ``bad_rows``, ``bad_columns``: the row and the
    column of each value (in row order) that is not a finite decimal number (``1``, ``-2.5``,
    ``.5e-3`` are; ``nan``, ``inf``, ``1e999``, ``abc``, ``1-2`` are not: where rply meets one of
    the last four it stops, and Open3D returns memory it never wrote); ``cut``: the body ends in
    the last row, without a newline. ``chunks``: (byte offset, end, rows before it) of each part
    of ``body`` checked at a time, from which :meth:`text` finds a row again."""

    body: bytes
    counts: np.ndarray
    bad_rows: np.ndarray
    bad_columns: np.ndarray
    cut: bool
    chunks: tuple[tuple[int, int, int], ...] = ()

    def text(self, row: int) -> str:
        """Row ``row`` as text, stripped."""
        k = max(i for i, (_, _, before) in enumerate(self.chunks) if before <= row)
        off, stop, before = self.chunks[k]
        starts, ends, counts, _, _ = _ply_ascii_chunk(np.frombuffer(self.body, np.uint8, stop - off, off), self.body, off)
        line = np.flatnonzero(counts)[row - before]
        return bytes(self.body[off + starts[line]:off + ends[line]]).decode("ascii", "replace").strip()

    def value(self, row: int, column: int) -> str:
        """The value in that row and column, as text."""
        return self.text(row).split()[column]


#: bytes of an ASCII PLY body checked at a time (at line ends): the check holds about 20 times
#: this, and 4 bytes a vertex, besides the body (mapped, not read); 300,000 points: 3.4 MB, 0.07 s
_PLY_CHUNK = 1 << 17


def ply_ascii_rows(body: bytes, skip: int, n: int, start: int = 0) -> PlyAsciiRows:
    """The rows of the ASCII PLY body that is ``body[start:]`` (``bytes``, or an ``mmap`` of the
    file) as :class:`PlyAsciiRows`: found and checked by numpy on the bytes, a part at a time up
    to the last row, with no list of lines and no number parsed (Open3D's read, after, parses
    them), so that the check costs a fraction of the read it guards."""
    counts, bad_rows, bad_cols, chunks = [], [], [], []
    found, off, cut = 0, start, False               # found: lines that hold values, up to off
    while off < len(body) and found < skip + n:
        stop = body.rfind(b"\n", off, off + _PLY_CHUNK) + 1 if off + _PLY_CHUNK < len(body) else len(body)
        if stop <= off:                             # a line longer than a part: to its end
            stop = body.find(b"\n", off) + 1 or len(body)
        _, ends, cnt, bl, bc = _ply_ascii_chunk(np.frombuffer(body, np.uint8, stop - off, off), body, off)
        full = cnt > 0
        rank = np.cumsum(full) - 1 + found - skip    # the row each line with values is
        rows = np.flatnonzero(full & (rank >= 0) & (rank < n))
        if len(rows):
            chunks.append((off, stop, found - skip))    # the row its first line with values would be
            counts.append(cnt[rows].astype(np.int32))
            cut = stop == len(body) and int(ends[rows[-1]]) == stop - off
        r = rank[bl]
        ok = (r >= 0) & (r < n)
        bad_rows.append(r[ok])
        bad_cols.append(bc[ok])
        found += int(np.count_nonzero(full))
        off = stop
    z = np.zeros(0, np.int64)
    cnt = np.concatenate(counts) if counts else np.zeros(0, np.int32)
    br = np.concatenate(bad_rows) if bad_rows else z
    bc = np.concatenate(bad_cols) if bad_cols else z
    order = np.lexsort((bc, br))
    return PlyAsciiRows(body, cnt, br[order].astype(np.int64), bc[order].astype(np.int64), cut, tuple(chunks))


def _ply_ascii_chunk(a: np.ndarray, body: bytes, off: int):
    """The lines of ``a`` (bytes of an ASCII PLY body from ``off``, whole lines): (starts, ends,
    counts of values, and the line and column of each value that is not a finite decimal number).
    Past one pass over the bytes, the work is on those that are not digits (whitespace, signs,
    dots, exponents)."""
    ap = np.empty(len(a) + 2, np.uint8)     # the bytes, a space either side: ap[i] is byte i - 1
    ap[0] = ap[-1] = ord(" ")
    ap[1:-1] = a
    nd = np.flatnonzero((ap - np.uint8(48)) > 9)     # where (in ap) the bytes that are not digits are
    cc = _BYTE_CLASS[ap[nd]]
    w = nd[cc == _WS]                       # whitespace, the two ends included
    between = np.flatnonzero(np.diff(w) > 1)
    vs, ve = w[between], w[between + 1] - 1     # each value's bytes: a[vs:ve]
    newline = np.zeros(len(w), bool)
    newline[1:-1] = a[w[1:-1] - 1] == 10
    line_of = np.cumsum(newline)[between]   # the line each value is on
    nl = w[newline] - 1
    counts = np.bincount(line_of, minlength=len(nl) + 1)
    if len(a) and a[-1] == 10:              # a line ends the chunk: no line after it
        counts = counts[:-1]
        line_starts, line_ends = np.concatenate([[0], nl[:-1] + 1]), nl
    else:
        line_starts, line_ends = np.concatenate([[0], nl + 1]), np.concatenate([nl, [len(a)]])
    # each sign, dot and exponent where it may stand (by the bytes either side), and no other byte
    at = cc.astype(np.uint32) << 16
    at |= ap[nd - 1].astype(np.uint32) << 8
    at |= ap[np.minimum(nd + 1, len(ap) - 1)]
    wrong = [nd[~_NEIGHBOURS_OK[at]]]
    del at
    # one dot and one exponent at most in a value, the dot first: of the bytes that are not
    # digits, no two dots, two exponents, or a dot after an exponent (its sign between) follow
    # each other with only digits between
    x, y = cc[:-1], cc[1:]
    pair = ((x == _DOT) & (y == _DOT)) | ((x == _EXP) & ((y == _EXP) | (y == _DOT)))
    pair[:-1] |= (x[:-1] == _EXP) & (y[:-1] == _SIGN) & ((y[1:] == _DOT) | (y[1:] == _EXP) | (y[1:] == _SIGN))
    wrong.append(nd[1:][pair])
    # too large for a double (strtod's ±HUGE_VAL, which rply refuses): a positive exponent of
    # 100 or more (or of more than 3 digits), or a value over 100 characters: checked one by one
    j = np.flatnonzero(cc == _EXP)                  # never the last: that is whitespace
    signed = cc[j + 1] == _SIGN
    first_digit = nd[j] + 1 + signed                # in ap
    ndig = np.where(signed, nd[np.minimum(j + 2, len(nd) - 1)], nd[j + 1]) - first_digit
    minus = signed & (ap[nd[j + 1]] == ord("-"))
    lead0 = ap[first_digit] == ord("0")
    big = nd[j][~minus & ((ndig > 3) | ((ndig == 3) & ~lead0))]
    flagged = np.unique(np.searchsorted(vs, np.concatenate(wrong) - 1, side="right") - 1)
    maybe = np.setdiff1d(np.union1d(np.searchsorted(vs, big - 1, side="right") - 1, np.flatnonzero(ve - vs > 100)),
                         flagged)
    huge = [k for k in maybe.tolist() if not _finite_number(body[off + vs[k]:off + ve[k]])]
    bad = np.union1d(flagged, np.array(huge, np.int64)).astype(np.int64)
    bad = bad[bad >= 0]
    first = np.cumsum(counts) - counts
    return line_starts, line_ends, counts, line_of[bad], bad - first[line_of[bad]]


def _finite_number(text: bytes) -> bool:
    """Whether ``text`` reads as a finite number."""
    try:
        return bool(np.isfinite(float(text)))
    except ValueError:
        return False



@dataclass(frozen=True)
class PlyHeader:
    """A PLY file's header: ``format`` ("ascii", "binary_little_endian", "binary_big_endian");
    ``elements``: (name, count, [(property, type or None for a list)]) in file order; ``size``:
    bytes up to and including the ``end_header`` line."""

    format: str
    elements: tuple[tuple[str, int, tuple[tuple[str, str | None], ...]], ...]
    size: int

    @property
    def vertices(self) -> int:
        return next((n for name, n, _ in self.elements if name == "vertex"), 0)


def read_ply_header(path: Path) -> PlyHeader:
    """The header of a PLY file (ASCII, up to ``end_header``). FormatError naming the file for one
    that is not a PLY or whose header is broken (no format, a count that is no number)."""
    with open(path, "rb") as f:
        head = f.read(_PLY_MAX_HEADER)
    if not head.startswith(b"ply"):
        raise FormatError(f"{path}: not a PLY file (it does not begin with 'ply')")
    found = ply_header_size(head)            # a line of its own: a comment may hold the word
    if found is None:
        raise FormatError(f"{path}: the PLY header has no end_header line")
    end, size = found
    fmt = None
    elements: list[tuple[str, int, list]] = []
    for raw in head[:end].decode("ascii", errors="replace").splitlines()[1:]:
        w = raw.split()
        if not w or w[0] in ("comment", "obj_info"):
            continue
        try:
            if w[0] == "format":
                fmt = w[1]
            elif w[0] == "element":
                elements.append((w[1], int(w[2]), []))
            elif w[0] == "property" and elements:
                elements[-1][2].append((w[-1], None if w[1] == "list" else w[1]))
        except (IndexError, ValueError):
            raise FormatError(f"{path}: PLY header line {raw.strip()!r} is not valid") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise FormatError(f"{path}: PLY header gives no known format (ascii, binary_little_endian or "
                          f"binary_big_endian), got {fmt!r}")
    return PlyHeader(fmt, tuple((n, c, tuple(ps)) for n, c, ps in elements), size)


def _check_ascii_rows(path: Path, rows: PlyAsciiRows, names: list[str], cols: list[int], fixed: bool,
                      n: int) -> None:
    """FormatError naming the file for the first of the vertex rows (of properties ``names``,
    coordinates in columns ``cols``; ``fixed``: no list property) that is short of values or
    holds a value that is no finite number, or for fewer than ``n`` rows (:func:`_check_ply_body`)."""
    need = max(len(names) if fixed else 0, max(cols, default=-1) + 1)
    found = len(rows.counts)
    short = np.flatnonzero(rows.counts < need)
    # a value that is no finite number: any coordinate; of another property, "nan" passes
    # (Open3D reads it as NaN, and only the coordinates are used)
    odd = next(((int(r), int(c)) for r, c in zip(rows.bad_rows, rows.bad_columns)
                if c in cols or rows.value(int(r), int(c)).lower().lstrip("+-") != "nan"), None)
    i_short = int(short[0]) if len(short) else found
    if i_short < found and (odd is None or i_short <= odd[0]):
        i = i_short
        if i == found - 1 and (found < n or rows.cut):      # cut off mid-line
            raise FormatError(f"{path}: truncated: header says {n} vertices, read {i}")
        raise FormatError(f"{path}: vertex {i} has {int(rows.counts[i])} values, the header gives {len(names)}")
    if odd is not None:
        i, col = odd
        what = names[col] if fixed and col < len(names) else f"value {col + 1}"
        raise FormatError(f"{path}: vertex {i}: {what} = {rows.value(i, col)!r} is not a finite number")
    if found < n:
        raise FormatError(f"{path}: truncated: header says {n} vertices, read {found}")


def _check_ply_body(path: Path, hdr: PlyHeader) -> None:
    """FormatError naming the file when its vertices are not all there: a binary file shorter than
    the header's vertex count needs (where the vertex and earlier elements have fixed-size rows),
    an ASCII one with fewer vertex lines (blank lines are passed over, as Open3D's reader does), a
    line short of values, or a value that is no finite number (a coordinate; of another property,
    one that is no number: Open3D's reader stops there and returns memory it never wrote)."""
    n = hdr.vertices
    if hdr.format == "ascii":
        skip = 0
        for name, count, _ in hdr.elements:        # one line a row in ASCII
            if name == "vertex":
                break
            skip += count
        props = dict(hdr.elements[[e[0] for e in hdr.elements].index("vertex")][2])
        names = list(props)
        cols = [names.index(c) for c in ("x", "y", "z") if c in names]
        fixed = all(t is not None for t in props.values())
        with open(path, "rb") as f:     # mapped, not read: a line list of 300,000 points held 20 MB
            if path.stat().st_size <= hdr.size:
                _check_ascii_rows(path, ply_ascii_rows(b"", skip, n), names, cols, fixed, n)
            else:
                with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
                    _check_ascii_rows(path, ply_ascii_rows(mm, skip, n, hdr.size), names, cols, fixed, n)
        return
    offset = 0
    for name, count, props in hdr.elements:
        if any(t is None or t not in _PLY_SIZES for _, t in props):
            return                                 # rows of varying size: Open3D's count is the check
        stride = sum(_PLY_SIZES[t] for _, t in props)
        if name == "vertex":
            have = max(0, path.stat().st_size - hdr.size - offset)
            if stride and have < n * stride:
                raise FormatError(f"{path}: truncated: header says {n} vertices, read {have // stride}")
            return
        offset += count * stride


def read_ply(path: Path) -> PointCloud:
    """Read a PLY point cloud's vertices (metres assumed, no CRS). The header is read first
    (:func:`read_ply_header`): FormatError naming the file for a file that is not a PLY, one
    truncated ("header says N vertices, read M"; Open3D reads such a file in part, padding it
    with zeros, and only prints a warning), an ASCII value that is no number, or non-finite
    coordinates."""
    import open3d as o3d

    hdr = read_ply_header(path)
    if hdr.vertices == 0:
        raise FormatError(f"{path}: no points read (the PLY header gives no vertices: not a point cloud, or empty)")
    _check_ply_body(path, hdr)
    pcd = o3d.io.read_point_cloud(str(path), format="ply")
    xyz = np.asarray(pcd.points, float)
    if len(xyz) == 0:
        raise FormatError(f"{path}: no points read (not a PLY point cloud, or empty)")
    if len(xyz) != hdr.vertices:
        raise FormatError(f"{path}: truncated: header says {hdr.vertices} vertices, read {len(xyz)}")
    bad = ~np.all(np.isfinite(xyz), 1)
    if bad.any():
        raise FormatError(f"{path}: {int(bad.sum())} of {len(xyz)} vertices have NaN or infinite coordinates "
                          f"(the first: vertex {int(np.argmax(bad))})")
    return PointCloud(xyz, np.floor(xyz.min(0)), None, (1.0, 1.0))


def read_point_cloud(path: Path) -> PointCloud:
    """Read a .las/.laz/.ply cloud (see module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: point cloud does not exist")
    suf = path.suffix.lower()
    if suf in (".las", ".laz"):
        pc = read_las(path)
    elif suf == ".ply":
        pc = read_ply(path)
    else:
        raise InputError(f"{path}: unknown point cloud type {suf!r} (.las, .laz or .ply)")
    if not np.all(np.isfinite(pc.xyz_m)):
        raise InputError(f"{path}: the point cloud has NaN or infinite coordinates")
    return pc


def write_ply(path: Path, xyz: np.ndarray) -> None:
    """(N, 3) points to a binary PLY."""
    import open3d as o3d

    if not o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))):
        raise FormatError(f"{path}: could not write PLY")

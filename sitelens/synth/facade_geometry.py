"""The synthetic facade: its layout on the drawing and its triangle mesh in the facade frame.

Facade frame F (metres): x along the drawing's x (right), y up, z out of the main plane towards
the viewer. The main plane (the drawing plane) is z = 0, so a point ``(x, y, 0)`` of F is the
drawing point ``(x, y)``. World ENU = ``R_world_from_facade @ p_F`` with columns ``(a, up, n)``
(see :func:`R_world_from_facade`).

Everything here is deterministic: the layout does not depend on the seed.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely

# Surface materials, one per triangle.
WALL, REVEAL, GLASS, DOOR, RELIEF, METAL, GROUND, SCAFFOLD, CRANE, LOAD, NEIGHBOUR_L, NEIGHBOUR_R, ROOF = range(13)
MATERIAL_NAMES = ("wall", "reveal", "glass", "door", "relief", "metal", "ground", "scaffold",
                  "crane", "load", "neighbour", "neighbour", "roof")
SURFACE_OF_MATERIAL = ("wall", "relief", "window", "door", "relief", "relief", "ground", "occluder",
                       "occluder", "occluder", "neighbour", "neighbour", "relief")

MARKER_SIZE_M = 0.40        # black square of a printed ArUco marker
MARKER_BORDER_M = 0.08      # white quiet border around it


@dataclass(frozen=True)
class Rect:
    """Axis-aligned rectangle in drawing metres: x0 < x1, y0 < y1."""

    x0: float
    y0: float
    x1: float
    y1: float

    def grow(self, d: float) -> "Rect":
        return Rect(self.x0 - d, self.y0 - d, self.x1 + d, self.y1 + d)

    def overlaps(self, o: "Rect") -> bool:
        return self.x0 < o.x1 and o.x0 < self.x1 and self.y0 < o.y1 and o.y0 < self.y1

    def corners(self) -> np.ndarray:
        """(4, 2) TL, TR, BR, BL as seen on the drawing (y up)."""
        return np.array([[self.x0, self.y1], [self.x1, self.y1], [self.x1, self.y0], [self.x0, self.y0]], float)


@dataclass(frozen=True)
class Marker:
    """A printed ArUco marker (DICT_4X4_50) on the main plane; ``x0, y0`` is its bottom-left."""

    id: int
    x0: float
    y0: float
    size: float
    cluster: int
    role: str  # "reference" or "test"

    @property
    def rect(self) -> Rect:
        return Rect(self.x0, self.y0, self.x0 + self.size, self.y0 + self.size)

    @property
    def sheet(self) -> Rect:
        return self.rect.grow(MARKER_BORDER_M)

    def corners_drawing_m(self) -> np.ndarray:
        """(4, 2) TL, TR, BR, BL of the black square, drawing metres."""
        return self.rect.corners()


@dataclass(frozen=True)
class Balcony:
    x0: float
    x1: float
    y: float        # top of the slab
    depth: float


@dataclass(frozen=True)
class FacadeLayout:
    """What is on the facade, in drawing metres. ``pilasters`` carry their depth in z."""

    width_m: float
    height_m: float
    windows: tuple[Rect, ...]
    doors: tuple[Rect, ...]
    pilasters: tuple[Rect, ...]
    pilaster_depth: float
    plinth_top: float
    bands: tuple[tuple[float, float], ...]           # string courses (y0, y1)
    cornice: tuple[float, float, float]              # y0, y1, depth
    balconies: tuple[Balcony, ...]
    markers: tuple[Marker, ...]
    clusters: tuple[Rect, ...]
    window_recess: float = 0.22
    door_recess: float = 0.30

    @property
    def reference_ids(self) -> list[int]:
        return [m.id for m in self.markers if m.role == "reference"]

    @property
    def test_ids(self) -> list[int]:
        return [m.id for m in self.markers if m.role == "test"]


def default_layout() -> FacadeLayout:
    """The 24 m × 14 m facade: 3 bays between pilasters, 3 storeys, a cornice, 2 balconies,
    3 marker clusters (8 reference markers on each cluster's perimeter, 3 test markers inside)."""
    W, H = 24.0, 14.0
    pil_w = 0.5
    pil_x = (0.0, 7.75, 15.75, 23.5)
    pilasters = tuple(Rect(x, 0.0, x + pil_w, 12.5) for x in pil_x)
    clusters = (Rect(2.55, 1.25, 5.75, 3.45), Rect(10.4, 8.2, 13.6, 10.4), Rect(18.4, 8.2, 21.6, 10.4))
    markers: list[Marker] = []
    mid = 0
    s = MARKER_SIZE_M
    for ci, c in enumerate(clusters):
        xs = (c.x0, (c.x0 + c.x1) / 2, c.x1)
        ys = (c.y0, (c.y0 + c.y1) / 2, c.y1)
        perimeter = [(xs[0], ys[2]), (xs[1], ys[2]), (xs[2], ys[2]), (xs[2], ys[1]),
                     (xs[2], ys[0]), (xs[1], ys[0]), (xs[0], ys[0]), (xs[0], ys[1])]
        for (cx, cy) in perimeter:
            markers.append(Marker(mid, cx - s / 2, cy - s / 2, s, ci, "reference"))
            mid += 1
        w, h = c.x1 - c.x0, c.y1 - c.y0
        inside = [(c.x0 + 0.25 * w, c.y0 + 0.75 * h), (c.x0 + 0.5 * w, c.y0 + 0.5 * h), (c.x0 + 0.75 * w, c.y0 + 0.25 * h)]
        for (cx, cy) in inside:
            markers.append(Marker(mid, cx - s / 2, cy - s / 2, s, ci, "test"))
            mid += 1
    keep_out = [c.grow(MARKER_BORDER_M + s / 2 + 0.15) for c in clusters]
    storeys = ((1.0, 3.1), (4.9, 6.9), (8.4, 10.4), (11.1, 12.1))  # window sill/head heights
    bays = [(pil_x[i] + pil_w, pil_x[i + 1]) for i in range(3)]
    doors = (Rect(11.15, 0.0, 12.85, 2.9),)
    windows: list[Rect] = []
    for (b0, b1) in bays:
        bw = b1 - b0
        for si, (y0, y1) in enumerate(storeys):
            n = 3 if si > 0 else 2
            ww = 1.25 if si < 3 else 1.0
            for k in range(n):
                cx = b0 + bw * (k + 0.5) / n
                r = Rect(cx - ww / 2, y0, cx + ww / 2, y1)
                if any(r.grow(0.1).overlaps(d) for d in doors) or any(r.overlaps(ko) for ko in keep_out):
                    continue
                windows.append(r)
    balconies = (Balcony(9.9, 14.1, 4.75, 1.1), Balcony(1.5, 6.2, 8.25, 0.9), Balcony(17.3, 22.2, 4.75, 0.9))
    return FacadeLayout(width_m=W, height_m=H, windows=tuple(windows), doors=doors, pilasters=pilasters,
                        pilaster_depth=0.38, plinth_top=0.7, bands=((4.45, 4.62),), cornice=(12.55, 13.15, 0.55),
                        balconies=balconies, markers=tuple(markers), clusters=clusters)


# ---------------------------------------------------------------------------------------------
# Mesh
# ---------------------------------------------------------------------------------------------
@dataclass
class MeshBuilder:
    """Collects triangles (facade frame, metres) with one material per triangle."""

    vertices: list[np.ndarray] = field(default_factory=list)
    triangles: list[np.ndarray] = field(default_factory=list)
    materials: list[np.ndarray] = field(default_factory=list)
    _n: int = 0

    def add(self, v: np.ndarray, t: np.ndarray, material: int) -> None:
        v = np.asarray(v, np.float64).reshape(-1, 3)
        t = np.asarray(t, np.int64).reshape(-1, 3)
        self.vertices.append(v)
        self.triangles.append(t + self._n)
        self.materials.append(np.full(len(t), material, np.int32))
        self._n += len(v)

    def quad(self, p0, p1, p2, p3, material: int) -> None:
        self.add(np.array([p0, p1, p2, p3]), np.array([[0, 1, 2], [0, 2, 3]]), material)

    def box(self, x0, x1, y0, y1, z0, z1, material: int) -> None:
        v = np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], float)
        # vertex index = 4*ix + 2*iy + iz
        faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        t = []
        for a, b, c, d in faces:
            t += [[a, b, c], [a, c, d]]
        self.add(v, np.array(t), material)

    def beam(self, p0, p1, thickness: float, material: int) -> None:
        """A square beam of side ``thickness`` from ``p0`` to ``p1`` (any direction)."""
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        d = p1 - p0
        d = d / np.linalg.norm(d)
        ref = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        e1 = np.cross(d, ref)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(d, e1)
        h = thickness / 2
        offs = [(-h, -h), (h, -h), (h, h), (-h, h)]
        v = [p + a * e1 + b * e2 for p in (p0, p1) for (a, b) in offs]
        t = []
        for i in range(4):
            j = (i + 1) % 4
            t += [[i, j, 4 + j], [i, 4 + j, 4 + i]]
        t += [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7]]
        self.add(np.array(v), np.array(t), material)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(vertices (N, 3) float32, triangles (M, 3) uint32, materials (M,) int32)``."""
        return (np.concatenate(self.vertices).astype(np.float32),
                np.concatenate(self.triangles).astype(np.uint32),
                np.concatenate(self.materials))


def _wall_with_openings(mb: MeshBuilder, layout: FacadeLayout) -> None:
    outer = shapely.box(0.0, 0.0, layout.width_m, layout.height_m)
    holes = shapely.union_all([shapely.box(r.x0, r.y0, r.x1, r.y1) for r in layout.windows + layout.doors])
    wall = outer.difference(holes)
    tris = shapely.constrained_delaunay_triangles(wall)
    for tri in shapely.get_parts(tris):
        xy = np.asarray(tri.exterior.coords)[:3]
        v = np.column_stack([xy, np.zeros(3)])
        # orient so that the normal is +z (towards the viewer)
        if np.cross(v[1] - v[0], v[2] - v[0])[2] < 0:
            v = v[[0, 2, 1]]
        mb.add(v, np.array([[0, 1, 2]]), WALL)


def _opening(mb: MeshBuilder, r: Rect, depth: float, back: int) -> None:
    z = -depth
    mb.quad((r.x0, r.y0, 0), (r.x0, r.y0, z), (r.x0, r.y1, z), (r.x0, r.y1, 0), REVEAL)
    mb.quad((r.x1, r.y0, 0), (r.x1, r.y1, 0), (r.x1, r.y1, z), (r.x1, r.y0, z), REVEAL)
    mb.quad((r.x0, r.y0, 0), (r.x1, r.y0, 0), (r.x1, r.y0, z), (r.x0, r.y0, z), REVEAL)
    mb.quad((r.x0, r.y1, 0), (r.x0, r.y1, z), (r.x1, r.y1, z), (r.x1, r.y1, 0), REVEAL)
    mb.quad((r.x0, r.y0, z), (r.x1, r.y0, z), (r.x1, r.y1, z), (r.x0, r.y1, z), back)


def build_static_mesh(layout: FacadeLayout) -> MeshBuilder:
    """The building, its neighbours, the ground, the scaffold and the crane mast (facade frame)."""
    mb = MeshBuilder()
    W, H = layout.width_m, layout.height_m
    _wall_with_openings(mb, layout)
    for r in layout.windows:
        _opening(mb, r, layout.window_recess, GLASS)
        mb.box(r.x0 - 0.06, r.x1 + 0.06, r.y0 - 0.09, r.y0, 0.0, 0.07, RELIEF)       # sill
    for r in layout.doors:
        _opening(mb, r, layout.door_recess, DOOR)
    # plinth, interrupted by doors
    xs = [0.0]
    for d in sorted(layout.doors, key=lambda d: d.x0):
        xs += [d.x0, d.x1]
    xs.append(W)
    for i in range(0, len(xs), 2):
        if xs[i + 1] > xs[i]:
            mb.box(xs[i], xs[i + 1], 0.0, layout.plinth_top, 0.0, 0.08, RELIEF)
    for p in layout.pilasters:
        mb.box(p.x0, p.x1, p.y0, p.y1, 0.0, layout.pilaster_depth, RELIEF)
    for (y0, y1) in layout.bands:
        mb.box(0.0, W, y0, y1, 0.0, 0.10, RELIEF)
    cy0, cy1, cd = layout.cornice
    mb.box(0.0, W, cy0, cy1, 0.0, cd, RELIEF)
    mb.box(0.0, W, cy0 - 0.18, cy0, 0.0, cd * 0.6, RELIEF)
    for b in layout.balconies:
        mb.box(b.x0, b.x1, b.y - 0.18, b.y, 0.0, b.depth, RELIEF)
        zf = b.depth - 0.04
        mb.box(b.x0, b.x1, b.y + 0.95, b.y + 1.0, zf - 0.03, zf + 0.03, METAL)     # hand rail
        mb.box(b.x0, b.x1, b.y + 0.08, b.y + 0.12, zf - 0.02, zf + 0.02, METAL)    # bottom rail
        for x in np.arange(b.x0 + 0.03, b.x1 - 0.02, 0.14):
            mb.box(x - 0.012, x + 0.012, b.y, b.y + 0.95, zf - 0.012, zf + 0.012, METAL)
        for (sx0, sx1) in ((b.x0, b.x0 + 0.04), (b.x1 - 0.04, b.x1)):            # side rails
            mb.box(sx0, sx1, b.y + 0.95, b.y + 1.0, 0.0, b.depth, METAL)
            mb.box(sx0, sx1, b.y, b.y + 1.0, zf - 0.03, zf + 0.03, METAL)
    # the building's body: roof and side walls
    mb.quad((0, H, 0), (W, H, 0), (W, H, -12), (0, H, -12), ROOF)
    mb.quad((0, 0, 0), (0, H, 0), (0, H, -12), (0, 0, -12), RELIEF)
    mb.quad((W, 0, 0), (W, 0, -12), (W, H, -12), (W, H, 0), RELIEF)
    # neighbours, set back from the main plane so that they are never mistaken for it
    mb.box(-16.0, 0.0, 0.0, 9.0, -12.0, -0.6, NEIGHBOUR_L)
    mb.box(W, W + 15.0, 0.0, 11.0, -12.0, -1.1, NEIGHBOUR_R)
    # ground
    # ground: one plane 1 mm below the facade's foot (so the door's threshold does not z-fight with it)
    mb.quad((-80, -1e-3, -30.0), (-80, -1e-3, 90), (104, -1e-3, 90), (104, -1e-3, -30.0), GROUND)
    _scaffold(mb)
    _crane_mast(mb)
    return mb


def _scaffold(mb: MeshBuilder) -> None:
    """A one-lift-and-a-bit scaffold in front of the right bay's ground floor."""
    xs = (16.5, 18.6, 20.7, 22.8)
    zs = (0.85, 1.85)
    top = 4.4
    d = 0.05
    for x in xs:
        for z in zs:
            mb.beam((x, 0.0, z), (x, top, z), d, SCAFFOLD)
        for y in (2.0, 4.0):
            mb.beam((x, y, zs[0] - 0.1), (x, y, zs[1] + 0.1), d, SCAFFOLD)
    for z in zs:
        for y in (0.3, 2.0, 3.0, 4.0):
            mb.beam((xs[0] - 0.3, y, z), (xs[-1] + 0.3, y, z), d, SCAFFOLD)
    for i in range(len(xs) - 1):
        mb.beam((xs[i], 0.1, zs[1]), (xs[i + 1], 2.0, zs[1]), d, SCAFFOLD)  # face braces
    mb.box(xs[0] - 0.3, xs[-1] + 0.3, 2.02, 2.07, zs[0], zs[1], SCAFFOLD)    # boards


CRANE_MAST = np.array([-14.0, 0.0, 26.0])     # facade frame, foot of the tower crane
CRANE_HEIGHT = 21.0
CRANE_JIB = 42.0


def _lattice(mb: MeshBuilder, p0: np.ndarray, p1: np.ndarray, width: float, chord: float,
             material: int, up_hint=(0.0, 1.0, 0.0)) -> None:
    """A triangular lattice girder from p0 to p1 (chords + zig-zag diagonals)."""
    d = p1 - p0
    L = float(np.linalg.norm(d))
    d = d / L
    e1 = np.cross(d, np.asarray(up_hint, float))
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.cross(d, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(e1, d)
    offs = [width / 2 * e1, -width / 2 * e1, width * 0.87 * e2]
    for o in offs:
        mb.beam(p0 + o, p1 + o, chord, material)
    n = max(2, int(L / width))
    for k in range(n):
        a = p0 + d * L * k / n
        b = p0 + d * L * (k + 1) / n
        for i in range(3):
            o0, o1 = offs[i], offs[(i + 1) % 3]
            mb.beam(a + o0, b + o1, chord * 0.6, material)


def _crane_mast(mb: MeshBuilder) -> None:
    p0 = CRANE_MAST + np.array([0.0, 0.0, 0.0])
    p1 = CRANE_MAST + np.array([0.0, CRANE_HEIGHT, 0.0])
    _lattice(mb, p0, p1, 1.6, 0.12, CRANE, up_hint=(0.0, 0.0, 1.0))


def crane_hook(t_frac: float) -> np.ndarray:
    """Hook position (facade frame) at flight fraction ``t_frac``: the load waits above the left
    bay, is carried across the front of the facade (2.6 m out, at the top storey) between
    t = 0.2 and 0.6, then waits above the right bay. ``t_frac`` > 1 parks it far away."""
    if t_frac > 1.0:
        return np.array([60.0, 11.0, 30.0])
    k = float(np.clip((t_frac - 0.2) / 0.4, 0.0, 1.0))
    k = k * k * (3 - 2 * k)
    return np.array([4.0 + 16.0 * k, 10.9 + 0.3 * np.sin(9.0 * t_frac), 2.6])


def build_dynamic_mesh(t_frac: float) -> MeshBuilder:
    """The crane's slewing jib, hoist rope and hanging load at flight fraction ``t_frac``."""
    mb = MeshBuilder()
    hook = crane_hook(t_frac)
    top = CRANE_MAST + np.array([0.0, CRANE_HEIGHT + 0.8, 0.0])
    horiz = np.array([hook[0] - top[0], 0.0, hook[2] - top[2]])
    direction = horiz / np.linalg.norm(horiz)
    tip = top + direction * CRANE_JIB
    tail = top - direction * 12.0
    _lattice(mb, tail, tip, 1.2, 0.10, CRANE)
    trolley = top + horiz
    mb.beam(trolley - [0.0, 0.1, 0.0], hook + [0.0, 0.9, 0.0], 0.035, METAL)
    mb.box(hook[0] - 0.7, hook[0] + 0.7, hook[1] - 0.45, hook[1] + 0.45, hook[2] - 0.5, hook[2] + 0.5, LOAD)
    # the load's slings
    for sx in (-0.6, 0.6):
        mb.beam(hook + [sx, 0.45, 0.0], hook + [0.0, 0.9, 0.0], 0.02, METAL)
    return mb


def R_world_from_facade(azimuth_deg: float) -> np.ndarray:
    """(3, 3) rotation, facade frame → ENU: columns a (drawing x), up, n = a × up (facing)."""
    az = np.radians(azimuth_deg)
    a = np.array([np.sin(az), np.cos(az), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    n = np.cross(a, up)
    return np.column_stack([a, up, n])

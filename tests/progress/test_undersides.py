"""A slab seen only from below (a ceiling, a canopy): its underside's points are its own.

The points in an element's bottom band were all taken for what it stands on (the ground by a
wall's foot); a slab over a room stands on nothing where the photos see it, and a built ceiling
came out "not built" with no points."""
from __future__ import annotations

import numpy as np

from sitelens.io.ifc import IfcElement
from sitelens.progress.status import ViewCamera, element_status

# the 12 triangles of a box, wound outward: bottom, top, −y, +y, −x, +x
_FACES = np.array([(0, 2, 1), (1, 2, 3), (4, 5, 6), (5, 7, 6), (0, 1, 4), (1, 5, 4),
                   (2, 6, 3), (3, 6, 7), (0, 4, 2), (2, 4, 6), (1, 3, 5), (3, 7, 5)])


def _box(name: str, lo, hi, cls: str = "IfcWall") -> IfcElement:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[x, y, z] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])])
    return IfcElement(name, cls, name, "L0", v, _FACES, (cls, "IfcElement"))


def _camera(c, target, w: int = 800, h: int = 600, f: float = 600.0) -> ViewCamera:
    c, target = np.asarray(c, float), np.asarray(target, float)
    z = (target - c) / np.linalg.norm(target - c)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0.0, 0.0])
    R = np.stack([x, np.cross(z, x), z])
    return ViewCamera(f"c{tuple(c)}", np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]]), w, h, R, -R @ c)


def _face(lo, hi, axis: int, density: float, rng) -> np.ndarray:
    """Points spread over the axis-aligned rectangle lo..hi (lo[axis] == hi[axis])."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    n = int(np.prod([hi[d] - lo[d] for d in range(3) if d != axis]) * density)
    p = lo + rng.random((n, 3)) * (hi - lo)
    p[:, axis] = lo[axis]
    return p


D = 20.0                                                # points a m² on every surface the photos see


def _room(seed: int, ceiling_cast: bool):
    """An 8 × 6 m room of four 3 m walls under a slab at 3.0–3.3 m, 20 photos from inside at
    1.6 m, and points on the walls' inner faces, the floor and (when cast) the slab's underside."""
    rng = np.random.default_rng(seed)
    walls = [_box("south", (0, 0, 0), (8, 0.3, 3)), _box("north", (0, 5.7, 0), (8, 6, 3)),
             _box("west", (0, 0.3, 0), (0.3, 5.7, 3)), _box("east", (7.7, 0.3, 0), (8, 5.7, 3))]
    slab = _box("ceiling", (0, 0, 3.0), (8, 6, 3.3), "IfcSlab")
    cams = [_camera((cx, cy, 1.6), t) for cx, cy in ((2, 2), (6, 4), (2, 4), (6, 2))
            for t in ((4, -5, 1.5), (4, 11, 1.5), (-5, 3, 1.5), (13, 3, 1.5), (4.01, 3.01, 10))]
    faces = [_face((0, 0.3, 0), (8, 0.3, 3), 1, D, rng), _face((0, 5.7, 0), (8, 5.7, 3), 1, D, rng),
             _face((0.3, 0.3, 0), (0.3, 5.7, 3), 0, D, rng), _face((7.7, 0.3, 0), (7.7, 5.7, 3), 0, D, rng)]
    if ceiling_cast:
        faces.append(_face((0.3, 0.3, 3.0), (7.7, 5.7, 3.0), 2, D, rng))     # the slab's underside
    faces.append(_face((0.3, 0.3, 0.0), (7.7, 5.7, 0.0), 2, D, rng))         # the floor
    pts = np.vstack(faces)
    pts += rng.normal(0, 0.02, pts.shape)
    return walls, slab, cams, pts


def test_a_ceiling_slab_seen_from_inside_the_room_is_built():
    walls, slab, cams, pts = _room(0, ceiling_cast=True)
    st = {e.name: e for e in element_status(walls + [slab], pts, cams).elements}
    assert all(st[w.name].status == "built" for w in walls), {k: v.status for k, v in st.items()}
    assert st["ceiling"].status == "built" and st["ceiling"].points > 0.8 * st["ceiling"].visible_area_m2 * D
    # the floor's points by the walls' feet are still the ground's: the walls' counts are their faces'
    assert all(st[w.name].points < 1.15 * st[w.name].visible_area_m2 * D for w in walls)


def test_a_slab_with_nothing_on_its_underside_is_not_built():
    """The same room, its ceiling not cast: no points at 3 m, and the slab, seen from below, is
    not built (the wall tops' points by it are the walls')."""
    walls, slab, cams, pts = _room(1, ceiling_cast=False)
    st = {e.name: e for e in element_status(walls + [slab], pts, cams).elements}
    assert st["ceiling"].status == "not_built", st["ceiling"]

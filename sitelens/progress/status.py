"""Per-element progress from an as-built point cloud and the cameras that made it (D4AR-style).

For each planned element (an :class:`~sitelens.io.ifc.IfcElement`), with the as-built points and
cameras in one metric, z-up frame (the pipeline uses the plan's, shifted to its centre: ``pipeline.in_plan_frame``):

- **points**: as-built points within ``tolerance_m`` of the plan whose nearest planned surface
  is this element's (Open3D ``RaycastingScene.compute_closest_points`` over all elements) and
  lies on a face the cameras see, above the element's bottom band (``tolerance_m``, or a quarter
  of a thin element's height): not the underside or the foot of a wall on the ground, where the
  ground's own points are;
- **visible area**: surface samples (one per ``sample_spacing_m``²) seen by at least ``min_views``
  cameras: in front of the camera and inside its image, within ``max_range_m``, facing it at
  no more than ``max_incidence_deg``, not hidden behind another planned element (a ray cast
  from the camera centre), and not under the ground (below the lowest as-built points under
  the plan: ``ground_level``; footings are not seen). Elements clearly absent (evidence under half the built threshold) are
  taken out of the occluders and the visibility is computed once more: what is not there hides
  nothing;
- **expected points** = the site's own density (median points per visible m² over the
  elements that clearly have points) × the element's visible area.

- **height reach** (elements at least ``tall_m`` tall: walls, columns): how high its points
  reach over how high it is seen (90th percentiles of the height above its foot).

Status: ``built`` when points ≥ ``min_points`` and ≥ ``built_fraction`` × expected, and, for a
tall element, its points reach ≥ ``min_height_reach`` of its seen height;
``not_built`` when it is not built by that rule although ≥ ``min_expected`` points were expected
(it was well seen, and nothing stood there); ``not_observed`` otherwise (too little of it was
seen to tell). Built elements are told by points lying on their surfaces at all, not by a full
cover: a sparse SfM cloud is uneven (texture, occlusion by unplanned things such as scaffolds),
while an element that is not there gets next to none. On the synthetic site (two seeds at two
sizes, GPS only and with control points) the evidence was ≥ 0.09 for built elements (the lowest:
a wall behind the scaffold) and ≤ 0.02 for elements not built, but up to 0.13 on a GPS-only
model whose plan still stood 0.28 m too low after ICP (a storey not built, right above built walls).
Hence ``built_fraction`` 0.05: where temporary works hide what is there it still says built.
The storey that was not built right above built walls is told by the height reach instead:
its few points all lie in its lowest fifth (reach ≤ 0.19 on that model), while every built wall
of three synthetic seeds, GPS only, reached ≥ 0.75 (``benchmarks/progress.py``); hence 0.35. A blank built wall
can still read as not built; the evidence ratio (points / expected) is reported beside the status.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from sitelens.io.ifc import IfcElement

STATUSES = ("built", "not_built", "not_observed")


@dataclass(frozen=True)
class ViewCamera:
    """A registered photo: pinhole K (3, 3) pixels, image size, R_cam_from_world (3, 3) and
    t_cam_from_world (3,) in the frame of the comparison (OpenCV axes: x right, y down, z forward),
    all of the stored pixels; orientation: its EXIF Orientation (how it is turned to be shown)."""

    name: str
    K: np.ndarray
    width: int
    height: int
    R: np.ndarray
    t: np.ndarray
    orientation: int = 1

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t


@dataclass(frozen=True)
class StatusOptions:
    """Thresholds of the status rule (metres, degrees, counts)."""

    tolerance_m: float = 0.2
    sample_spacing_m: float = 0.25
    min_views: int = 2
    max_range_m: float = 80.0
    max_incidence_deg: float = 75.0
    min_points: int = 5
    built_fraction: float = 0.05
    min_expected: float = 20.0
    min_height_reach: float = 0.35     # tall elements: points must reach this share of the seen height
    tall_m: float = 1.0                # elements at least this tall are held to min_height_reach


@dataclass(frozen=True)
class ElementStatus:
    """Status of one element; areas in m², counts of as-built points."""

    guid: str
    ifc_class: str
    name: str
    storey: str | None
    status: str
    points: int
    area_m2: float
    visible_area_m2: float
    expected_points: float | None
    evidence: float | None          # points / expected (None when the density is unknown)
    height_reach: float | None = None   # tall elements: how high its points reach / how high it is seen

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class ProgressStatus:
    """All elements' statuses, the density that set the expectation (points per visible m²),
    and which as-built points lie on no planned element (``unplanned``: indices)."""

    elements: tuple[ElementStatus, ...]
    density_points_per_m2: float | None
    options: StatusOptions
    points_total: int
    point_element: np.ndarray = field(repr=False)    # (N,) element index per point, -1: on none

    @property
    def unplanned(self) -> np.ndarray:
        return np.nonzero(self.point_element < 0)[0]

    def counts(self) -> dict[str, int]:
        return {s: sum(e.status == s for e in self.elements) for s in STATUSES}


def plan_scene(meshes: list[IfcElement], keep: np.ndarray | None = None
               ) -> tuple[o3d.t.geometry.RaycastingScene, np.ndarray]:
    """A ray-casting scene of the elements (those with ``keep`` True) and a lookup array from
    Open3D geometry id to element index (-1 for ids of no element)."""
    scene = o3d.t.geometry.RaycastingScene()
    ids = []
    for i, m in enumerate(meshes):
        if keep is None or keep[i]:
            ids.append((int(scene.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)),
                                                o3d.core.Tensor(m.faces.astype(np.uint32)))), i))
    lut = np.full(max((g for g, _ in ids), default=0) + 1, -1, np.int64)
    for g, i in ids:
        lut[g] = i
    return scene, lut


def surface_samples(m: IfcElement, spacing_m: float, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """About area / spacing² points spread uniformly over the mesh, with their faces' unit normals
    (the mesh winding's outward side) and face indices."""
    a = m.face_areas()
    n = max(4, int(math.ceil(a.sum() / spacing_m**2)))
    tri = rng.choice(len(a), size=n, p=a / a.sum()) if a.sum() > 0 else np.zeros(n, int)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    t = m.vertices[m.faces[tri]]
    p = (1 - s)[:, None] * t[:, 0] + (s * (1 - r2))[:, None] * t[:, 1] + (s * r2)[:, None] * t[:, 2]
    nrm = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return p, nrm, tri


def ground_level(points: np.ndarray, meshes: list[IfcElement], opts: StatusOptions,
                 min_points: int = 50) -> float | None:
    """Height (m, the comparison's frame) of the lowest surface the photos saw under the plan: the
    1st percentile of the as-built points' z within the plan's xy bounding box, less
    ``tolerance_m``; None with fewer than ``min_points`` points there. Nothing in the plan stands
    for the ground, so without it a footing 0.3 m below grade counted as seen from every camera
    (then "not built", and a target of the plan's ICP). An open pit lowers it: what lies in the
    pit stays visible. It is one level for the whole plan: on a site sloping by more than a
    footing's depth, footings under its upper side lie above it and still count as seen (as do
    all, where stray points below grade, a reflection in a puddle, reach the 1st percentile)."""
    pts = np.asarray(points, float).reshape(-1, 3)
    if not meshes or len(pts) < min_points:
        return None
    v = np.concatenate([m.vertices for m in meshes])
    lo, hi = v[:, :2].min(0), v[:, :2].max(0)
    under = pts[np.all((pts[:, :2] >= lo) & (pts[:, :2] <= hi), axis=1), 2]
    if len(under) < min_points:
        return None
    return float(np.percentile(under, 1)) - opts.tolerance_m


def views_per_sample(samples: np.ndarray, normals: np.ndarray, cams: list[ViewCamera],
                      scene: o3d.t.geometry.RaycastingScene, opts: StatusOptions,
                      ground_z: float | None = None) -> np.ndarray:
    """(S,) how many cameras see each sample (unoccluded by the scene's surfaces, and not below
    ``ground_z``, under the ground: ``ground_level``)."""
    seen = np.zeros(len(samples), np.int32)
    if ground_z is not None:
        buried = samples[:, 2] < ground_z
        if buried.all():
            return seen
        if buried.any():
            seen[~buried] = views_per_sample(samples[~buried], normals[~buried], cams, scene, opts)
            return seen
    cos_max = math.cos(math.radians(opts.max_incidence_deg))
    for c in cams:
        C = c.centre
        xc = samples @ c.R.T + c.t
        z = xc[:, 2]
        ok = z > 0.1
        uv = np.full((len(samples), 2), -1.0)
        uv[ok] = (xc[ok, :2] / z[ok, None]) @ c.K[:2, :2].T + c.K[:2, 2]
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < c.width) & (uv[:, 1] >= 0) & (uv[:, 1] < c.height)
        d = C[None] - samples
        dist = np.linalg.norm(d, axis=1)
        ok &= (dist > 0.05) & (dist <= opts.max_range_m)
        ok &= np.einsum("ij,ij->i", d, normals) >= cos_max * dist     # facing the camera, not grazing
        idx = np.nonzero(ok)[0]
        if not len(idx):
            continue
        dirs = -d[idx] / dist[idx, None]
        rays = np.hstack([np.repeat(C[None], len(idx), 0), dirs]).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        vis = hit >= dist[idx] - (0.05 + 0.002 * dist[idx])
        seen[idx[vis]] += 1
    return seen


def observed_surface(meshes: list[IfcElement], cams: list[ViewCamera], opts: StatusOptions = StatusOptions(), *,
                     spacing_m: float = 0.15, seed: int = 0, ground_z: float | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Samples (S, 3) and unit normals (S, 3) of the plan's surfaces that at least ``min_views``
    cameras see, every ``spacing_m``, above ``ground_z`` (``ground_level``): what as-built points
    can lie on (ICP's target).

    (A strip of ground round the elements' feet was tried as a height reference: on the
    synthetic site, whose ground yields no SfM points, it only drew the walls' lowest points
    down, 0.18 m of bias on a control-point model; left out.)"""
    rng = np.random.default_rng(seed)
    smp = [surface_samples(m, spacing_m, rng) for m in meshes]
    S = np.concatenate([a for a, _, _ in smp])
    N = np.concatenate([b for _, b, _ in smp])
    keep = views_per_sample(S, N, cams, plan_scene(meshes)[0], opts, ground_z) >= opts.min_views
    return S[keep], N[keep]


def _bottom_band(meshes: list[IfcElement], opts: StatusOptions) -> np.ndarray:
    """Per element, the height (m) below which it touches what it stands on: its lowest z plus
    tolerance_m, or a quarter of its height for a thin element such as a slab."""
    zmin = np.array([m.vertices[:, 2].min() for m in meshes])
    zmax = np.array([m.vertices[:, 2].max() for m in meshes])
    return zmin + np.minimum(opts.tolerance_m, 0.25 * (zmax - zmin))


def _on_a_support(contact: np.ndarray, pts: np.ndarray, point_el: np.ndarray, meshes: list[IfcElement],
                  ground_z: float | None, opts: StatusOptions) -> np.ndarray:
    """``contact`` (points in their element's bottom band) kept only where something holds
    them up: the element stands on the ground (its foot within tolerance_m of ``ground_z``, or
    of the plan's lowest foot without it), or the point lies within tolerance_m of another
    element (the wall a slab rests on). The underside of a slab seen as a ceiling, a canopy or
    a beam's soffit stands on nothing there: its points are its own, and were all thrown out
    (a built ceiling slab came out "not built")."""
    lo = np.array([m.vertices.min(axis=0) for m in meshes])
    hi = np.array([m.vertices.max(axis=0) for m in meshes])
    zmin = lo[:, 2]
    floor = ground_z + opts.tolerance_m if ground_z is not None else zmin.min()
    stands = zmin <= floor + opts.tolerance_m
    cand = contact & (point_el >= 0)
    cand[cand] = ~stands[point_el[cand]]
    out = contact.copy()
    for i in np.unique(point_el[cand]):
        idx = np.flatnonzero(cand & (point_el == i))
        # the elements whose boxes come within 2 tolerance_m of this one's: its points lie within
        # tolerance_m of it, so only those can lie within tolerance_m of them (a scene of a few
        # elements per element, not of the whole plan)
        reach = 2 * opts.tolerance_m
        others = np.all((lo <= hi[i] + reach) & (hi >= lo[i] - reach), axis=1)
        others[i] = False
        if not others.any():
            out[idx] = False
            continue
        sc = plan_scene(meshes, others)[0]
        cp = sc.compute_closest_points(o3d.core.Tensor(pts[idx].astype(np.float32)))
        out[idx] = np.linalg.norm(cp["points"].numpy() - pts[idx], axis=1) <= opts.tolerance_m
    return out


def element_status(meshes: list[IfcElement], points: np.ndarray, cams: list[ViewCamera],
                   opts: StatusOptions = StatusOptions(), *, seed: int = 0) -> ProgressStatus:
    """Status of every planned element from as-built points (N, 3) and cameras, all in one frame."""
    if not meshes:
        raise ValueError("no planned elements")
    pts = np.asarray(points, float).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    everything = np.ones(len(meshes), bool)
    ground_z = ground_level(pts, meshes, opts)
    scene, lut = plan_scene(meshes)
    # points → nearest planned surface (element, and which of its faces)
    point_el = np.full(len(pts), -1, np.int64)
    point_face = np.full(len(pts), -1, np.int64)
    contact = np.zeros(len(pts), bool)
    first_face = np.concatenate([[0], np.cumsum([len(m.faces) for m in meshes])])
    if len(pts):
        cp = scene.compute_closest_points(o3d.core.Tensor(pts.astype(np.float32)))
        d = np.linalg.norm(cp["points"].numpy() - pts, axis=1)
        gids = cp["geometry_ids"].numpy().astype(np.int64)
        near = d <= opts.tolerance_m
        point_el[near] = lut[gids[near]]
        # the band where an element stands on the ground or a slab holds the support's points too
        contact = near.copy()
        contact[near] = cp["points"].numpy()[near, 2] <= _bottom_band(meshes, opts)[point_el[near]]
        contact = _on_a_support(contact, pts, point_el, meshes, ground_z, opts)
        point_face[near] = first_face[point_el[near]] + cp["primitive_ids"].numpy().astype(np.int64)[near]
    samples = [surface_samples(m, opts.sample_spacing_m, rng) for m in meshes]
    S = np.concatenate([s for s, _, _ in samples])
    N = np.concatenate([n for _, n, _ in samples])
    owner = np.concatenate([np.full(len(s), i) for i, (s, _, _) in enumerate(samples)])
    sample_face = np.concatenate([first_face[i] + f for i, (_, _, f) in enumerate(samples)])
    sampled = np.zeros(first_face[-1], bool)
    sampled[sample_face] = True
    areas = np.array([m.area_m2() for m in meshes])

    zmin = np.array([m.vertices[:, 2].min() for m in meshes])
    height = np.array([m.vertices[:, 2].max() for m in meshes]) - zmin

    def _height_reach(on: np.ndarray, seen: np.ndarray) -> list[float | None]:
        """Tall elements (≥ tall_m): the 90th percentile of its points' height above its foot over
        that of its seen surface samples. A wall whose points all lie in its lowest part (the top of
        the built storey below, when the plan sits a few decimetres low) did not rise."""
        out: list[float | None] = [None] * len(meshes)
        for i in np.nonzero(height >= opts.tall_m)[0]:
            zp = pts[on & (point_el == i), 2]
            zs = S[(owner == i) & seen, 2]
            if len(zp) < opts.min_points or len(zs) < opts.min_points:
                continue
            hs = float(np.percentile(zs, 90)) - zmin[i]
            if hs > 0:
                out[i] = float(np.clip((np.percentile(zp, 90) - zmin[i]) / hs, 0.0, 1.5))
        return out

    def classify(occluders: np.ndarray) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray, float | None]:
        sc = scene if occluders.all() else plan_scene(meshes, occluders)[0]
        views = views_per_sample(S, N, cams, sc, opts, ground_z)
        frac = np.bincount(owner, weights=(views >= opts.min_views).astype(float), minlength=len(meshes))
        frac /= np.maximum(np.bincount(owner, minlength=len(meshes)), 1)
        vis_area = frac * areas
        # a point counts for its element only on a face some cameras see: not on the underside
        # of a wall standing on the ground, where the ground's own points lie
        seen_face = ~sampled
        seen_face[sample_face[views >= opts.min_views]] = True
        on = (point_el >= 0) & seen_face[np.maximum(point_face, 0)] & ~contact
        n_pts = np.bincount(point_el[on], minlength=len(meshes))
        dens = [n_pts[i] / vis_area[i] for i in range(len(meshes))
                if vis_area[i] >= 1.0 and n_pts[i] >= 2 * opts.min_points]
        rho = float(np.median(dens)) if dens else None
        expected = vis_area * rho if rho is not None else np.full(len(meshes), np.nan)
        reach = _height_reach(on, views >= opts.min_views)
        st = []
        for i in range(len(meshes)):
            built = n_pts[i] >= opts.min_points and (rho is None or n_pts[i] >= opts.built_fraction * expected[i])
            built &= not (reach[i] is not None and reach[i] < opts.min_height_reach)
            if built:
                st.append("built")
            elif rho is not None and expected[i] >= opts.min_expected:
                st.append("not_built")
            else:
                st.append("not_observed")
        return st, n_pts, vis_area, expected, rho, reach


    # what is not there hides nothing: classify once more without the elements that are clearly
    # absent (evidence under half the built threshold). Taking out a wall that is only doubtful
    # (hidden behind a scaffold, say) would open the building's inside to the cameras.
    st, n_pts, vis_area, expected, rho, reach = classify(everything)
    if rho is not None:
        gone = np.array([s == "not_built" and n_pts[i] < 0.5 * opts.built_fraction * expected[i]
                         for i, s in enumerate(st)])
        if gone.any() and not gone.all():
            st, n_pts, vis_area, expected, rho, reach = classify(~gone)
    out = []
    for i, m in enumerate(meshes):
        e = None if rho is None else float(expected[i])
        out.append(ElementStatus(m.guid, m.ifc_class, m.name, m.storey, st[i], int(n_pts[i]), float(areas[i]),
                                 float(vis_area[i]), e, None if not e else float(n_pts[i] / e), reach[i]))
    return ProgressStatus(tuple(out), rho, opts, len(pts), point_el)

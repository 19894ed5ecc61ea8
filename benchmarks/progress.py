"""Benchmark of as-planned vs as-built progress (``sitelens progress``, D4AR). Prints figures;
``--json`` prints one JSON document.

Synthetic (``synth photos`` writes the plan, its schedule and which elements were built), for
each seed: the photo log reconstructed with GPS only and with control points, then per element
the status against the truth (decided = built or not built; not observed is no claim), the
plan's placement error (the true camera centres placed like the plan against the model's own
cameras, i.e. how far the plan sits from where the as-built model puts the site) by the
georeference alone and after ICP, and the seconds.

Real: the buildingSMART Duplex IFC (``../shared/data/ifc_models``): elements read and seconds
(there is no as-built capture of it).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sitelens.io.ifc import read_ifc  # noqa: E402
from sitelens.progress.align import align_plan  # noqa: E402
from sitelens.progress.pipeline import run_progress  # noqa: E402
from sitelens.reconstruct.georegister import EnuOrigin  # noqa: E402
from sitelens.reconstruct.pipeline import reconstruct  # noqa: E402
from sitelens.reconstruct.sfm import SfmOptions  # noqa: E402

DATA = Path(os.environ.get("SITELENS_DATA", REPO.parent / "shared" / "data"))


def _placement_error_m(model: Path, plan: Path, T: np.ndarray, truth: dict) -> tuple[float, float]:
    cams = json.loads((model / "cameras.json").read_text())
    tc = {v["image"]: np.array(v["center_enu_m"]) for v in truth["views"]}
    c_true = np.array([tc[e["image"]] for e in cams["images"]])
    c_model = np.array([e["center_m"] for e in cams["images"]])
    T0 = align_plan(read_ifc(plan), EnuOrigin(**cams["origin"])).enu_from_plan
    err = [float(np.linalg.norm(c_true @ M[:3, :3].T + M[:3, 3] - c_model, axis=1).mean()) for M in (T0, T)]
    return err[0], err[1]


def bench_seed(work: Path, seed: int, views: int, size: tuple[int, int]) -> dict:
    from sitelens.synth.photos import write_photo_site

    s = write_photo_site(work / f"site{seed}", seed=seed, n_views=views, width=size[0], height=size[1])
    truth = json.loads(Path(s["truth"]).read_text())
    built = {e["guid"]: e["built"] for e in truth["plan"]["elements"]}
    out: dict = {"seed": seed, "views": views, "elements": len(built), "built_in_truth": sum(built.values())}
    for kind in ("gps", "gcp"):
        t = time.perf_counter()
        m = reconstruct(Path(s["images"]), work / f"model{seed}-{kind}", SfmOptions(max_num_features=4000, seed=1),
                        gcp_path=Path(s["gcp"]) if kind == "gcp" else None)
        sfm_s = time.perf_counter() - t
        r = run_progress(m.model_dir, Path(s["plan"]), schedule=Path(s["schedule"]), overlays=0).report
        decided = [e for e in r["elements"] if e["status"] != "not_observed"]
        wrong = [e["name"] for e in decided if (e["status"] == "built") != built[e["guid"]]]
        before, after = _placement_error_m(m.model_dir, Path(s["plan"]), np.array(r["alignment"]["enu_from_plan"]),
                                           truth)
        ev_b = [e["evidence"] for e in r["elements"] if built[e["guid"]] and e["evidence"] is not None]
        ev_n = [e["evidence"] for e in r["elements"] if not built[e["guid"]] and e["evidence"] is not None]
        hr_b = [e["height_reach"] for e in r["elements"] if built[e["guid"]] and e.get("height_reach") is not None]
        hr_n = [e["height_reach"] for e in r["elements"] if not built[e["guid"]] and e.get("height_reach") is not None]
        icp = r["alignment"]["icp"]
        out[kind] = {"images_registered": m.images_registered, "points": r["points_total"],
                     "placed_by": r["alignment"]["method"], "decided": len(decided), "wrong": wrong,
                     "correct_fraction_of_decided": (len(decided) - len(wrong)) / max(len(decided), 1),
                     "counts": r["counts"], "states": r["states"],
                     "placement_error_georeference_m": round(before, 3), "placement_error_m": round(after, 3),
                     "icp_scale": icp["scale"] if icp else None,
                     "evidence_built_min": round(min(ev_b), 3) if ev_b else None,
                     "evidence_not_built_max": round(max(ev_n), 3) if ev_n else None,
                     "height_reach_built_min": round(min(hr_b), 3) if hr_b else None,
                     "height_reach_not_built_max": round(max(hr_n), 3) if hr_n else None,
                     "sfm_seconds": round(sfm_s, 1), "progress_seconds": r["seconds"]}
    return out


def bench_duplex() -> dict:
    p = DATA / "ifc_models" / "duplex.ifc"
    if not p.is_file():
        return {"skipped": f"{p} not found"}
    t = time.perf_counter()
    plan = read_ifc(p)
    s = time.perf_counter() - t
    n: dict[str, int] = {}
    for e in plan.elements:
        n[e.ifc_class] = n.get(e.ifc_class, 0) + 1
    return {"elements": len(plan.elements), "by_class": n, "ifc_classes_left_out": plan.skipped,
            "read_seconds": round(s, 2),
            "triangles": int(sum(len(e.faces) for e in plan.elements)),
            "site_lat_lon": [plan.site.lat_deg, plan.site.lon_deg] if plan.site else None}


def duplex_line(d: dict) -> str:
    """The text line of bench_duplex's result."""
    if "skipped" in d:
        return f"Duplex IFC: skipped ({d['skipped']})"
    left = d.get("ifc_classes_left_out") or {}
    return (f"Duplex IFC: {d['elements']} elements, {d['triangles']} triangles read in {d['read_seconds']:.1f} s"
            + (f"; left out {sum(left.values())} elements of " + ", ".join(f"{k} {v}" for k, v in sorted(left.items()))
               if left else ""))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--views", type=int, default=36)
    ap.add_argument("--size", type=int, nargs=2, default=[800, 600])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    work = Path(tempfile.mkdtemp(prefix="sitelens-bench-progress-"))
    try:
        out = {"machine_cpus": os.cpu_count(), "duplex": bench_duplex(),
               "synthetic": [bench_seed(work, sd, args.views, tuple(args.size)) for sd in args.seeds]}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(duplex_line(out["duplex"]))
    for s in out["synthetic"]:
        for k in ("gps", "gcp"):
            r = s[k]
            print(f"seed {s['seed']} {k}: {r['decided']}/{s['elements']} elements decided, "
                  f"{100 * r['correct_fraction_of_decided']:.0f}% right{' (wrong: ' + ', '.join(r['wrong']) + ')' if r['wrong'] else ''}; "
                  f"placed by {r['placed_by']}: plan {r['placement_error_georeference_m']:.2f} m off by the "
                  f"georeference, {r['placement_error_m']:.2f} m after; evidence built >= {r['evidence_built_min']}, "
                  f"not built <= {r['evidence_not_built_max']}; height reach built >= {r['height_reach_built_min']}, "
                  f"not built <= {r['height_reach_not_built_max']}; progress {r['progress_seconds']['total']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark of pipeline 3 (issue 5): stockpile volumes from depth frames, and point clouds.

    .venv/bin/python benchmarks/volume.py [--seeds 1 2] [--frames 300] [--size 848x480]
                                          [--grids 0.10 0.01] [--no-fuse] [--no-clouds] [--kinds K,…] [--json]

For each seed: a synthetic scan (piles of every kind with exact volumes, D435-like depth) is
written once into the cache folder (``--cache``, default ``benchmarks/.cache/volume``), then
measured in a fresh process per setting (so peak memory is that run's own): poses given at each
grid size, and with ``--fuse`` (EKF poses from the drifting raw sensors) at the first grid.
Figures: mean absolute volume error (%), how many errors lie within the 1σ and 2σ of each
object's own ``volume_error_m3`` (an honest estimate has about 68 % and 95 %), whether every pile was found and separated (each
pile matched by exactly one object whose centroid lies inside its footprint, no extra
objects; the mean over the piles matched, ``piles_scored`` of them), frames used (of those
asked for; empty, out of range), seconds per stage, peak resident memory (MiB). Real point clouds from
``../shared/data`` (``SITELENS_DATA``) are measured by the same stages when present.

Targets (issue 5): poses given ≤ 2 % mean abs error with every pile found; ``--fuse`` ≤ 3 %;
300 frames at 848×480 in ≤ 20 s at grid 0.10 m on the 2-core CPU.
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import queue
import resource
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("SITELENS_DATA", REPO.parent / "shared" / "data"))
# (file, grid m): the ODM cloud is dense (~90 pts/m²), the LiDAR tile sparse (~2 pts/m², in feet)
CLOUDS = {"drone_brighton_beach": ("drone_brighton_beach/model.laz", 0.25),
          "lidar_autzen": ("lidar_autzen/autzen_trim.laz", 1.0)}


def _child(kind: str, path: str, kw: dict, q) -> None:
    try:
        from sitelens.volume.pipeline import measure_point_cloud, measure_scan

        t0 = time.perf_counter()
        if kind == "scan":
            r = measure_scan(Path(path), **kw)
        else:
            r = measure_point_cloud(Path(path), **kw)
        wall = time.perf_counter() - t0
        doc = r.to_json()
        doc["wall_s"] = wall
        doc["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024   # Linux: KiB
        q.put(doc)
    except Exception as e:  # reported as a failed row, never hidden
        q.put({"error": f"{type(e).__name__}: {e}"})


def run_isolated(kind: str, path: Path, **kw) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(kind, str(path), kw, q))
    p.start()
    return wait_result(p, q)


def wait_result(p, q, poll_s: float = 1.0) -> dict:
    """The child's one result from ``q``; ``{"error": "exit N"}`` when it died without one (a crash,
    killed for memory) instead of waiting for ever."""
    while True:
        try:
            doc = q.get(timeout=poll_s)
            break
        except queue.Empty:
            if p.is_alive():
                continue
            try:        # it may have put its result just before it exited
                doc = q.get(timeout=poll_s)
                break
            except queue.Empty:
                p.join()
                return {"error": f"exit {p.exitcode}"}
    p.join()
    return doc


def score(doc: dict, truth: dict) -> dict:
    """Match piles to objects: an object matches a pile if its centroid is inside the pile's radius."""
    objs = doc.get("objects", [])
    rows, used = [], set()
    for p in truth["piles"]:
        hits = [i for i, o in enumerate(objs) if math.dist(o["centroid_m"][:2], p["center_m"]) < p["radius_m"]]
        row = {"kind": p["kind"], "truth_m3": round(p["volume_m3"], 4), "matches": len(hits)}
        if len(hits) == 1:
            o = objs[hits[0]]
            used.add(hits[0])
            row.update(measured_m3=o["volume_m3"], error_pct=round(100 * (o["volume_m3"] - p["volume_m3"]) / p["volume_m3"], 2),
                       hull_m3=o["volume_hull_m3"],
                       hull_error_pct=round(100 * (o["volume_hull_m3"] - p["volume_m3"]) / p["volume_m3"], 2),
                       est_error_pct=o.get("volume_error_pct"),
                       # |error| / the 1σ it was given, in m³ (not the rounded percentages); no σ at all: outside
                       sigmas=(round(abs(o["volume_m3"] - p["volume_m3"]) / o["volume_error_m3"], 3)
                               if o.get("volume_error_m3") else None))
        rows.append(row)
    # an object that is the union of two piles has its centroid between them: it matches none
    found = all(r["matches"] == 1 for r in rows)
    extra = len(objs) - len(used)
    errs = [abs(r["error_pct"]) for r in rows if "error_pct" in r]
    hull = [abs(r["hull_error_pct"]) for r in rows if "hull_error_pct" in r]
    # is volume_error_m3 an honest 1σ? (about 68 % of the errors within it, 95 % within 2σ)
    z = [math.inf if r["sigmas"] is None else r["sigmas"] for r in rows if "sigmas" in r]
    return {"piles": rows, "all_found_and_separated": found and extra == 0, "extra_objects": extra,
            "piles_scored": f"{len(errs)}/{len(rows)}",      # the mean and max are over these
            "mean_abs_error_pct": round(sum(errs) / len(errs), 3) if errs else None,
            "max_abs_error_pct": round(max(errs), 3) if errs else None,
            "mean_abs_hull_error_pct": round(sum(hull) / len(hull), 2) if hull else None,
            "within_1_sigma": f"{sum(v <= 1 for v in z)}/{len(z)}", "within_2_sigma": f"{sum(v <= 2 for v in z)}/{len(z)}"}


def ensure_scan(cache: Path, seed: int, frames: int, size: tuple[int, int], kinds: tuple[str, ...] | None = None) -> Path:
    from sitelens.synth.scan import KINDS, SynthScanConfig, synth_scan

    kinds = kinds or KINDS
    tag = "" if kinds == KINDS else "-" + "+".join(kinds)
    out = cache / f"scan-s{seed}-f{frames}-{size[0]}x{size[1]}{tag}"
    if not (out / "truth.json").exists():
        print(f"synthesising {out.name} (once; cached) …", file=sys.stderr)
        t0 = time.perf_counter()
        synth_scan(out, seed, SynthScanConfig(frames=frames, width=size[0], height=size[1], kinds=kinds))
        print(f"  {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", default="848x480")
    ap.add_argument("--grids", type=float, nargs="+", default=[0.10, 0.01])
    ap.add_argument("--no-fuse", action="store_true")
    ap.add_argument("--no-clouds", action="store_true")
    ap.add_argument("--kinds", default=None,
                    help="comma-separated pile kinds of the synthetic scans (default: the six of synth scan; "
                         "e.g. spread,cone,frustum,box for low wide heaps)")
    ap.add_argument("--cache", type=Path, default=REPO / "benchmarks" / ".cache" / "volume")
    ap.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    args = ap.parse_args(argv)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    args.cache.mkdir(parents=True, exist_ok=True)
    runs = []
    for seed in args.seeds:
        kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip()) if args.kinds else None
        scan = ensure_scan(args.cache, seed, args.frames, size, kinds)
        truth = json.loads((scan / "truth.json").read_text())
        settings = [("poses", g, False) for g in args.grids]
        if not args.no_fuse:
            settings.append(("fuse", args.grids[0], True))
        for name, grid, fuse in settings:
            print(f"seed {seed}: {name} grid {grid} …", file=sys.stderr)
            doc = run_isolated("scan", scan, grid_m=grid, fuse=fuse)
            row = {"seed": seed, "setting": name, "grid_m": grid, "frames": args.frames, "size": args.size,   # frames asked for
                   "kinds": [p["kind"] for p in truth["piles"]]}
            if "error" in doc:
                row["error"] = doc["error"]
            else:
                row.update(score(doc, truth), seconds=doc["seconds"], wall_s=round(doc["wall_s"], 2),
                           peak_rss_mib=round(doc["peak_rss_mib"], 1), icp_accepted=doc.get("icp_accepted"),
                           frames_used=doc.get("frames"), frames_empty=doc.get("frames_empty"),
                           frames_out_of_range=doc.get("frames_out_of_range"))
                if fuse:
                    row["ekf"] = doc.get("ekf")
            runs.append(row)
    clouds = []
    if not args.no_clouds:
        for name, (rel, grid) in CLOUDS.items():
            path = DATA / rel
            if not path.exists():
                clouds.append({"cloud": name, "skipped": f"{path} not present"})
                continue
            print(f"cloud {name} grid {grid} …", file=sys.stderr)
            doc = run_isolated("cloud", path, grid_m=grid)
            if "error" in doc:
                clouds.append({"cloud": name, "error": doc["error"]})
                continue
            objs = doc["objects"]
            clouds.append({"cloud": name, "grid_m": grid, "points": doc.get("points"), "crs": doc.get("crs"),
                           "unit_to_m": doc.get("unit_to_m"), "objects": len(objs),
                           "largest": objs[:5], "ground_plane": doc["ground_plane"],
                           "seconds": doc["seconds"], "peak_rss_mib": round(doc["peak_rss_mib"], 1)})
    report = {"benchmark": "volume", "runs": runs, "clouds": clouds,
              "targets": {"mean_abs_error_pct_poses": 2.0, "mean_abs_error_pct_fuse": 3.0,
                          "seconds_300_frames_848x480_grid_0.10": 20.0}}
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        for r in runs:
            if "error" in r:
                print(f"seed {r['seed']} {r['setting']} grid {r['grid_m']}: ERROR {r['error']}")
                continue
            s = r["seconds"]
            pc = lambda v: "n/a" if v is None else f"{v}%"  # noqa: E731
            print(f"seed {r['seed']} {r['setting']:5s} grid {r['grid_m']:.2f} m: mean |err| {pc(r['mean_abs_error_pct'])} "
                  f"over {r['piles_scored']} piles scored (max {pc(r['max_abs_error_pct'])}, hull "
                  f"{pc(r['mean_abs_hull_error_pct'])}), all found+separated "
                  f"{r['all_found_and_separated']} (extra {r['extra_objects']}), total {s.get('total_s')} s, "
                  f"peak {r['peak_rss_mib']} MiB")
            print(f"    frames: {r['frames_used']} used of {r['frames']} asked for ({r['frames_empty']} empty, "
                  f"{r['frames_out_of_range']} out of range)")
            print("    stages: " + ", ".join(f"{k} {v}" for k, v in s.items()))
            print("    piles (error ± the 1σ estimate): " + ", ".join(
                f"{p['kind']} {p.get('error_pct')} ± {p.get('est_error_pct')} %" for p in r["piles"])
                + f"; within 1σ {r['within_1_sigma']}, within 2σ {r['within_2_sigma']}")
        for c in clouds:
            if "skipped" in c or "error" in c:
                print(f"cloud {c['cloud']}: " + (f"skipped ({c['skipped']})" if "skipped" in c else f"ERROR {c['error']}"))
                continue
            print(f"cloud {c['cloud']}: {c['points']} points, unit→m {c['unit_to_m']}, {c['objects']} objects, "
                  f"total {c['seconds'].get('total_s')} s, peak {c['peak_rss_mib']} MiB; largest "
                  + ", ".join(f"{o['volume_m3']:.1f} m³" for o in c["largest"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())

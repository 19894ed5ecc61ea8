"""Benchmark of batch registration (a recorded flight): in process beside a local Dask cluster.

Registers the frames of the default synthetic flight (``benchmarks/.cache``, as register.py)
with one method, once in this process and once on ``--workers`` Dask worker processes, and
prints frames per second of each, the speed-up, and whether both gave the same results.
On this 2-core machine two workers are the most that can help.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from register import scene  # noqa: E402

from sitelens.io.telemetry import read_telemetry  # noqa: E402
from sitelens.register.batch import register_batch  # noqa: E402
from sitelens.register.scene import scene_site  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="features", choices=["gps", "fiducial", "features", "auto"])
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    sc_dir = scene("default", 120)
    scene_site(sc_dir)
    sc = json.loads((sc_dir / "scene.json").read_text())
    frames = [str(sc_dir / f) for f in sc["frames"][:args.frames]]
    tel = read_telemetry(sc_dir / "flight.srt")
    recs = [tel.for_frame(i, sc["fps"]) for i in range(len(frames))]
    a = register_batch(sc_dir / "site", frames, method=args.method, telemetry=recs, progress=False)
    b = register_batch(sc_dir / "site", frames, method=args.method, telemetry=recs, scheduler="local",
                       workers=args.workers, progress=False)
    same = all(x["ok"] == y["ok"] and (not x["ok"] or np.allclose(
        np.array(x["H_drawing_from_frame"]) / x["H_drawing_from_frame"][2][2],
        np.array(y["H_drawing_from_frame"]) / y["H_drawing_from_frame"][2][2], atol=1e-6))
        for x, y in zip(a.results, b.results))
    out = {"method": args.method, "frames": len(frames), "machine_cpus": os.cpu_count(),
           "in_process": {"frames_per_s": a.frames_per_s, "seconds": a.seconds,
                          "registered": sum(d["ok"] for d in a.results)},
           "dask_local": {"workers": b.workers, "frames_per_s": b.frames_per_s, "seconds": b.seconds,
                          "registered": sum(d["ok"] for d in b.results)},
           "speedup": b.frames_per_s / a.frames_per_s, "same_results": bool(same)}
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{args.method}, {len(frames)} frames of the default synthetic flight, {os.cpu_count()} CPUs")
    print(f"  in process:           {a.frames_per_s:5.1f} frames/s ({out['in_process']['registered']} registered)")
    print(f"  Dask, {b.workers} local workers: {b.frames_per_s:5.1f} frames/s ({out['dask_local']['registered']} "
          f"registered); speed-up {out['speedup']:.2f}x; same results: {same}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

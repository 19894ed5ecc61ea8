"""The ``make demo`` part of pipeline 3: a small synthetic scan measured end to end."""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from sitelens.synth.scan import SynthScanConfig, synth_scan
from sitelens.volume.pipeline import measure_scan
from sitelens.volume.report import write_outputs

logger = logging.getLogger(__name__)


def run_demo(out_dir: Path) -> dict:
    """Synthesise a scan (60 frames, 424×240, 4 piles) in ``out_dir/scan``, measure it, write
    ``out_dir/volume.json``, ``height_map.png`` and ``segmented.ply``; return paths and figures
    (each object's volume and its error against the exact truth)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scan = out_dir / "scan"
    if scan.exists() and (scan / "truth.json").exists():
        truth = json.loads((scan / "truth.json").read_text())
    else:
        truth = synth_scan(scan, 4, SynthScanConfig(frames=60, width=424, height=240, site_m=(14.0, 10.0), pile_scale=0.8,
                                                    kinds=("cone", "gaussian", "frustum", "box")))
    result = measure_scan(scan, grid_m=0.10)
    paths = write_outputs(result, out_dir)
    rows = []
    for p in truth["piles"]:
        best = min(result.objects, key=lambda o: (o.centroid_m[0] - p["center_m"][0]) ** 2
                   + (o.centroid_m[1] - p["center_m"][1]) ** 2, default=None)
        rows.append({"kind": p["kind"], "truth_m3": round(p["volume_m3"], 4),
                     "measured_m3": round(best.volume_m3, 4) if best else None,
                     "error_pct": round(100 * (best.volume_m3 - p["volume_m3"]) / p["volume_m3"], 2) if best else None})
    return {"scan": str(scan), "json": str(paths["json"]), "height_map_png": str(paths["png"]),
            "ply": str(paths["ply"]), "objects": len(result.objects), "piles": rows,
            "seconds": round(time.perf_counter() - t0, 2)}

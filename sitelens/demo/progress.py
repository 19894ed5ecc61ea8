"""The ``make demo`` part of pipeline 2b: a synthetic photo log, reconstructed with its photos'
GPS only, against its IFC plan and schedule (``sitelens progress``), scored against the truth of
which elements were built."""
from __future__ import annotations

import json
import time
from pathlib import Path

from sitelens.progress.pipeline import run_progress
from sitelens.reconstruct.pipeline import reconstruct
from sitelens.reconstruct.sfm import SfmOptions
from sitelens.synth.photos import write_photo_site


def run_demo(out_dir: Path, *, seed: int = 1, views: int = 30) -> dict:
    """Write the site (``out_dir/site``: photos, plan.ifc, schedule.csv, truth) and the model
    (``out_dir/model``, its ``progress/`` with progress.png and issues.bcfzip); return the figures."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    s = write_photo_site(out_dir / "site", seed=seed, n_views=views, width=640, height=480)
    m = reconstruct(Path(s["images"]), out_dir / "model", SfmOptions(max_num_features=2000, seed=1))
    r = run_progress(m.model_dir, Path(s["plan"]), schedule=Path(s["schedule"]))
    rep = r.report
    truth = {e["guid"]: e["built"] for e in json.loads(Path(s["truth"]).read_text())["plan"]["elements"]}
    decided = [e for e in rep["elements"] if e["status"] != "not_observed"]
    wrong = [e["name"] for e in decided if (e["status"] == "built") != truth[e["guid"]]]
    return {"photos": views, "images_registered": m.images_registered, "elements": len(rep["elements"]),
            "decided": len(decided), "wrong": wrong, "counts": rep["counts"], "states": rep["states"],
            "placed_by": rep["alignment"]["method"], "issues_topics": rep["issues"]["topics"],
            "progress_dir": str(r.out_dir), "seconds": round(time.perf_counter() - t0, 1)}

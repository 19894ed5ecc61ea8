"""Accuracy and speed of the features registration method on synthetic facade scenes.

For each scene (``sitelens synth facade`` output, see docs/SCENE_FORMAT.md): references are
registered to the drawing from their pairs files (``fit_homography``), one reference database is
built, and every frame is localised. Errors are measured at the truth's ``eval_points`` that lie on
the facade's main plane. Prints registered fraction, error p50/p95/max (cm), per-frame latency
median with the detect/match/ransac breakdown, and how well ``error_estimate_cm`` tracks the true
per-frame error (Pearson and Spearman correlation).

    .venv/bin/python benchmarks/features_speed.py /tmp/scene_default [--json] [--sweep]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from sitelens.geo.homography import apply_homography, fit_homography
from sitelens.register.features import FeatureConf, localize_features
from sitelens.register.refdb import ReferenceDB

logger = logging.getLogger("features_speed")

# Settings compared by --sweep: (label, overrides of FeatureConf)
SWEEP: list[tuple[str, dict[str, Any]]] = [
    ("default", dict()),
    ("paper-like: full res, 8000 kp, no fusion", dict(detect_scale=1.0, n_features=8000, fuse_references=False)),
    ("s0.75 n3000", dict(detect_scale=0.75, n_features=3000)),
    ("n1500 checks 32 knn 6", dict(n_features=1500, flann_checks=32, knn=6)),
    ("n2000", dict(n_features=2000)),
    ("checks 16", dict(flann_checks=16)),
    ("knn 6", dict(knn=6)),
    ("ransac 2 px", dict(ransac_px=2.0)),
    ("ransac 6 px", dict(ransac_px=6.0)),
    ("no fusion", dict(fuse_references=False)),
    ("ref n3000", dict(ref_n_features=3000)),
]


def load_scene(scene: Path) -> tuple[dict, list[dict], list[tuple[str, np.ndarray, np.ndarray, list]]]:
    """scene.json, truth frames, and per reference (id, grey image, H_drawing_from_ref fitted to its pairs, pairs)."""
    sc = json.loads((scene / "scene.json").read_text())
    truth = json.loads((scene / "truth.json").read_text())
    refs = []
    for i, ref in enumerate(sc["references"]):
        img = cv2.imread(str(scene / ref["image"]), cv2.IMREAD_GRAYSCALE)
        pairs = json.loads((scene / ref["pairs"]).read_text())
        px = np.array([p["px"] for p in pairs], float)
        dm = np.array([p["drawing_m"] for p in pairs], float)
        fit = fit_homography(px, dm, what=str(scene / ref["pairs"]))
        refs.append((Path(ref["image"]).stem, img, fit.H, pairs))
    return sc, truth["frames"], refs


def corr(a: np.ndarray, b: np.ndarray) -> tuple[float | None, float | None]:
    """Pearson and Spearman correlation of two 1-D arrays (None when undefined)."""
    if len(a) < 3 or np.std(a) == 0 or np.std(b) == 0:
        return None, None
    from scipy.stats import spearmanr

    return float(np.corrcoef(a, b)[0, 1]), float(spearmanr(a, b).statistic)


_DBS: dict[tuple[str, str], tuple[ReferenceDB, float]] = {}


def scene_db(scene: Path, refs: list, conf: FeatureConf) -> tuple[ReferenceDB, float]:
    """The scene's reference database for ``conf`` (built once per reference-side settings), and its build seconds."""
    key = (str(scene), conf.name)
    if key not in _DBS:
        t = time.perf_counter()
        db = ReferenceDB.from_arrays([r[0] for r in refs], [r[1] for r in refs], [r[2] for r in refs], conf,
                                     pairs=[r[3] for r in refs])
        _DBS[key] = (db, time.perf_counter() - t)
    return _DBS[key]


def run_scene(scene: Path, conf: FeatureConf, *, gps_noise_m: float | None, seed: int,
              limit: int | None, repeat: int = 1, gps_radius_m: float | None = None) -> dict[str, Any]:
    """gps_radius_m: the narrowing radius with gps_noise_m (default the pipeline's, RegisterConf().gps_radius_m)."""
    if gps_radius_m is None:
        from sitelens.register.pipeline import RegisterConf

        gps_radius_m = RegisterConf().gps_radius_m
    sc, frames, refs = load_scene(scene)
    db, build_s = scene_db(scene, refs, conf)
    rng = np.random.default_rng(seed)
    frames = frames[:limit] if limit else frames
    per_frame, pooled, statuses = [], [], {}
    lat, det, mat, ran, cpu = [], [], [], [], []
    est, true_rms = [], []
    for fr in tqdm(frames, desc=scene.name, unit="frame", disable=None):
        img = cv2.imread(str(scene / fr["frame"]), cv2.IMREAD_COLOR)
        if img is None:
            raise SystemExit(f"{scene / fr['frame']}: cannot read the frame")
        near = None
        if gps_noise_m is not None:
            H_true = np.asarray(fr["H_drawing_from_frame"], float)
            c = apply_homography(H_true, np.array([[img.shape[1] / 2, img.shape[0] / 2]]))[0]
            near = tuple(c + rng.normal(0, gps_noise_m, 2))
        c0 = time.process_time()
        r = localize_features(img, db, name=fr["frame"], conf=conf, near_drawing_m=near,
                               near_radius_m=gps_radius_m if near is not None else None)
        cpu_ms = (time.process_time() - c0) * 1e3
        timed = r
        for _ in range(repeat - 1):  # best of `repeat` runs: the least disturbed by other work on the machine
            c0 = time.process_time()
            again = localize_features(img, db, name=fr["frame"], conf=conf, near_drawing_m=near,
                                      near_radius_m=gps_radius_m if near is not None else None)
            cpu_ms = min(cpu_ms, (time.process_time() - c0) * 1e3)
            if again.latency_ms < timed.latency_ms:
                timed = again
        cpu.append(cpu_ms)
        statuses[r.status] = statuses.get(r.status, 0) + 1
        lat.append(timed.latency_ms)
        det.append(timed.timings_ms.get("detect", 0.0))
        mat.append(timed.timings_ms.get("match", 0.0))
        ran.append(timed.timings_ms.get("ransac", 0.0))
        row: dict[str, Any] = {"frame": fr["frame"], "status": r.status, "inliers": r.inliers,
                               "latency_ms": r.latency_ms, "reason": r.reason,
                               "references": list(r.references[:1])}
        pts = [p for p in fr["eval_points"] if p.get("on_main_plane", True)]
        if r.ok and pts:
            px = np.array([p["px"] for p in pts], float)
            dm = np.array([p["drawing_m"] for p in pts], float)
            e = np.linalg.norm(apply_homography(r.H_drawing_from_frame, px) - dm, axis=1) * 100
            pooled.append(e)
            row.update(error_p50_cm=float(np.median(e)), error_max_cm=float(e.max()),
                       error_rms_cm=float(np.sqrt(np.mean(e ** 2))), error_estimate_cm=r.error_estimate_cm)
            if r.error_estimate_cm is not None:
                est.append(r.error_estimate_cm)
                true_rms.append(row["error_rms_cm"])
        per_frame.append(row)
    e_all = np.concatenate(pooled) if pooled else np.zeros(0)
    frame_p95 = np.array([np.percentile(p, 95) for p in pooled]) if pooled else np.zeros(0)
    pear, spear = corr(np.array(est), np.array(true_rms))
    n = len(frames)
    q = lambda a, p: None if len(a) == 0 else float(np.percentile(a, p))  # noqa: E731
    return {
        "scene": str(scene), "frames": n, "references": db.n_references, "db_descriptors": db.n_descriptors,
        "db_build_s": build_s, "statuses": statuses,
        "gps_noise_m": gps_noise_m, "gps_radius_m": gps_radius_m if gps_noise_m is not None else None,
        "registered_fraction": (statuses.get("ok", 0) / n) if n else 0.0,
        "error_p50_cm": q(e_all, 50), "error_p95_cm": q(e_all, 95), "error_max_cm": q(e_all, 100),
        "frame_p95_error_p95_cm": q(frame_p95, 95),
        "latency_median_ms": q(np.array(lat), 50), "latency_p95_ms": q(np.array(lat), 95),
        "cpu_median_ms": q(np.array(cpu), 50),
        "detect_median_ms": q(np.array(det), 50), "match_median_ms": q(np.array(mat), 50),
        "ransac_median_ms": q(np.array(ran), 50),
        "estimate_vs_true_pearson": pear, "estimate_vs_true_spearman": spear,
        "estimate_over_true_median": (float(np.median(np.array(est) / np.maximum(true_rms, 1e-9)))
                                      if est else None),
        "per_frame": per_frame,
    }


def print_summary(label: str, res: dict[str, Any]) -> None:
    f = lambda v, fmt=".1f": "n/a" if v is None else format(v, fmt)  # noqa: E731
    print(f"{label}: {res['scene']}  {res['frames']} frames, {res['references']} refs "
          f"({res['db_descriptors']} descriptors, built in {res['db_build_s']:.1f} s)", file=sys.stderr)
    print(f"  registered {100 * res['registered_fraction']:.1f}%  statuses {res['statuses']}", file=sys.stderr)
    if res.get("gps_noise_m") is not None:
        print(f"  GPS narrowing: true centre + {res['gps_noise_m']:g} m noise, radius {res['gps_radius_m']:g} m",
              file=sys.stderr)
    print(f"  error (main plane eval points) p50 {f(res['error_p50_cm'], '.2f')} cm  p95 {f(res['error_p95_cm'], '.2f')} cm"
          f"  max {f(res['error_max_cm'], '.2f')} cm", file=sys.stderr)
    rep = f" (best of {res['timing_repeat']} per frame)" if res.get("timing_repeat", 1) > 1 else ""
    print(f"  latency{rep} median {f(res['latency_median_ms'])} ms (p95 {f(res['latency_p95_ms'])}): detect "
          f"{f(res['detect_median_ms'])}  match {f(res['match_median_ms'])}  ransac {f(res['ransac_median_ms'])} ms"
          f"  (process CPU {f(res['cpu_median_ms'])} ms)",
          file=sys.stderr)
    print(f"  error_estimate_cm vs true RMS error: pearson {f(res['estimate_vs_true_pearson'], '.2f')}  spearman "
          f"{f(res['estimate_vs_true_spearman'], '.2f')}  median ratio est/true {f(res['estimate_over_true_median'], '.2f')}",
          file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="*", type=Path, default=[Path("/tmp/scene_default")])
    ap.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    ap.add_argument("--sweep", action="store_true", help="compare several settings (see SWEEP)")
    ap.add_argument("--gps-noise-m", type=float, default=None,
                    help="narrow candidates with the true frame centre plus this Gaussian noise (m), within "
                         "--gps-radius-m (default the pipeline's RegisterConf().gps_radius_m)")
    ap.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads before running")
    ap.add_argument("--limit", type=int, default=None, help="only the first N frames of each scene")
    ap.add_argument("--per-frame", action="store_true", help="keep per-frame rows in the JSON")
    ap.add_argument("--repeat", type=int, default=1,
                    help="time each frame this many times and keep the fastest (accuracy from the first run)")
    for fld in dataclasses.fields(FeatureConf):
        kind = type(fld.default)
        parse = (lambda v: v.lower() in ("1", "true", "yes", "on")) if kind is bool else kind
        ap.add_argument(f"--{fld.name.replace('_', '-')}", type=parse, default=None, metavar=kind.__name__.upper(),
                        help=f"FeatureConf.{fld.name} (default {fld.default})")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    overrides = {f.name: getattr(args, f.name) for f in dataclasses.fields(FeatureConf)
                 if getattr(args, f.name) is not None}
    configs = [(lbl, {**o, **overrides}) for lbl, o in SWEEP] if args.sweep else [("features", overrides)]
    load = os.getloadavg()
    out: dict[str, Any] = {"cv2_threads": cv2.getNumThreads(), "cpu_count": os.cpu_count(),
                           "load_average_1min": load[0], "runs": []}
    print(f"cv2 threads {cv2.getNumThreads()}, {os.cpu_count()} CPUs, load average {load[0]:.2f} "
          "(other work on the machine slows wall-clock latencies)", file=sys.stderr)
    for scene in args.scenes:
        if not (scene / "scene.json").is_file():
            why = "no scene.json (make one with 'sitelens synth facade')"
            print(f"{scene}: skipped ({why})", file=sys.stderr)
            out["runs"].append({"scene": str(scene), "skipped": why})
            continue
        for label, o in configs:
            conf = FeatureConf(**o)
            res = run_scene(scene, conf, gps_noise_m=args.gps_noise_m, seed=0, limit=args.limit,
                            repeat=max(1, args.repeat),
                            gps_radius_m=o.get("gps_radius_m"))   # --gps-radius-m, else the pipeline's
            res["timing_repeat"] = max(1, args.repeat)
            res["label"], res["conf"] = label, dataclasses.asdict(conf)
            print_summary(label, res)
            if not args.per_frame:
                res.pop("per_frame")
            out["runs"].append(res)
    if args.json:
        print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

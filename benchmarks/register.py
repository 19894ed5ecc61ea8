#!/usr/bin/env python
"""Registration benchmark (issue 2): accuracy and speed of gps, fiducial and features.

Scenes: the default synthetic facade scene (seed 0, 120 frames, 1280x720) and the same
scene textured with real photographs from ../shared/data (opensfm_berlin + opensfm_lund;
skipped when that folder is absent). Scenes are cached in benchmarks/.cache/.

Targets (issue 2):
  fiducial: >= 95% of errors < 1 cm, max < 3 cm, <= 50 ms per frame
  features: >= 95% of frames registered, p95 error < 10 cm, <= 250 ms per frame median
  gps:      reported as the baseline (paper: 1.5 m)
The fiducial figures pool the registered frames among those whose truth shows enough
reference markers (or that registered); that subset is printed beside them (X/Y frames).
The paper's method (SIFT at full resolution on every frame against every reference) is
compared with the features method on the same first min(--frames, 30) frames.

    python benchmarks/register.py [--json] [--frames 120] [--quick]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CACHE = REPO / "benchmarks" / ".cache"
DATA = Path(os.environ.get("SITELENS_DATA", REPO.parent / "shared" / "data"))


def scene(name: str, frames: int, texture: str | Path = "default", seed: int = 0) -> Path:
    from sitelens.synth.facade import synth_facade

    out = CACHE / f"{name}-s{seed}-f{frames}"
    if not (out / "truth.json").is_file():
        if out.exists():
            shutil.rmtree(out)
        print(f"synthesising {out} ...", file=sys.stderr)
        synth_facade(out, seed=seed, frames=frames, texture=texture)
    return out


def real_texture_dir() -> Path | None:
    src = [DATA / "opensfm_berlin" / "images", DATA / "opensfm_lund" / "images"]
    if not all(d.is_dir() for d in src):
        return None
    d = CACHE / "real-textures"
    if not d.is_dir():
        d.mkdir(parents=True)
        for s in src:
            for p in sorted(s.glob("*.jpg")):
                shutil.copyfile(p, d / f"{s.parent.name}-{p.name}")
    return d


def paper_conf():
    """The paper's method: SIFT at full resolution, every reference tried, no GPS narrowing."""
    from sitelens.register.features import FeatureConf
    from sitelens.register.pipeline import RegisterConf

    fc = FeatureConf()
    kw = {}
    for k, v in (("detect_scale", 1.0), ("n_features", 8000), ("top_k", 1000), ("fuse_references", False)):
        if hasattr(fc, k):
            kw[k] = v
    return RegisterConf(method="features", features=replace(fc, **kw), gps_narrowing=False)


def targets(res: dict) -> dict:
    out = {}
    f = res.get("fiducial")
    if f:
        out["fiducial_95pct_below_1cm"] = f["fraction_below_1cm"] is not None and f["fraction_below_1cm"] >= 0.95
        out["fiducial_max_below_3cm"] = f["total"]["max_cm"] is not None and f["total"]["max_cm"] < 3.0
        out["fiducial_le_50ms"] = f["ms_per_frame_median"] <= 50.0
    g = res.get("features")
    if g:
        out["features_95pct_registered"] = g["registered_fraction"] >= 0.95
        out["features_p95_below_10cm"] = g["total"]["p95_cm"] is not None and g["total"]["p95_cm"] < 10.0
        out["features_le_250ms"] = g["ms_per_frame_median"] <= 250.0
    return out


PAPER_FRAMES = 30   # the paper's method is slow: compared on the first (at most) this many frames


def fiducial_subset(r) -> dict:
    """Which frames the fiducial figures pool: the registered ones among the frames whose truth
    shows enough reference markers (evaluate_scene's fiducial protocol: those, or registered)."""
    return {"registered": r.registered, "frames_showing_reference_markers": r.frames,
            "scene_frames": len(r.frames_detail),
            "registered_fraction": round(r.registered / r.frames, 4) if r.frames else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--quick", action="store_true", help="default scene only, no paper-method timing")
    ap.add_argument("--plot-dir", default=str(CACHE / "plots"))
    args = ap.parse_args()

    from sitelens.commands.register import format_eval
    from sitelens.register.evaluate import evaluate_scene, plot_cdf

    scenes = {"synthetic-default": scene("default", args.frames)}
    skipped: dict[str, str] = {}
    if args.quick:
        skipped["real-photographs"] = "--quick"
    else:
        tex = real_texture_dir()
        if tex is None:
            skipped["real-photographs"] = f"real data absent: {DATA / 'opensfm_berlin'} and {DATA / 'opensfm_lund'} needed"
        else:
            scenes["real-photographs"] = scene("realtex", args.frames, texture=tex)
    report: dict = {"machine": {"cpus": os.cpu_count()}, "scenes": {}}
    for sname, why in skipped.items():
        report["scenes"][sname] = {"skipped": why}
        print(f"{sname}: skipped ({why})", file=sys.stderr if args.json else sys.stdout)
    for sname, sdir in scenes.items():
        res, evals = {}, []
        for m in ("gps", "fiducial", "features"):
            t0 = time.perf_counter()
            r = evaluate_scene(sdir, m)
            evals.append(r)
            res[m] = r.to_json()
            res[m]["wall_s"] = round(time.perf_counter() - t0, 1)
            if not args.json:
                print(f"[{sname}] " + format_eval(r))
            if m == "fiducial":
                sub = res[m]["subset"] = fiducial_subset(r)
                if not args.json:
                    frac = "n/a" if sub["registered_fraction"] is None else f"{100 * sub['registered_fraction']:.1f}%"
                    print(f"[{sname}] fiducial figures pool {sub['registered']}/{sub['frames_showing_reference_markers']} "
                          f"frames whose truth shows reference markers ({frac} registered; "
                          f"{sub['scene_frames']} frames in the scene)")
        if args.quick:
            res["paper_features"] = {"skipped": "--quick"}
        else:
            n = min(len(evals[-1].frames_detail), PAPER_FRAMES)
            if n < len(evals[-1].frames_detail):      # the features method on the paper's frames
                same = evaluate_scene(sdir, "features", max_frames=n)
            else:
                same = evals[-1]
            r = evaluate_scene(sdir, "features", conf=paper_conf(), max_frames=n)
            res["paper_features"] = r.to_json()
            res["paper_features"]["compared_frames"] = n
            res["features_on_paper_frames"] = same.to_json()
            if not args.json:
                print(f"[{sname}] paper's method (full-res SIFT vs every reference, first {n} frames):\n" + format_eval(r))
                print(f"[{sname}] features method on the same {n} frames:\n" + format_eval(same))
        Path(args.plot_dir).mkdir(parents=True, exist_ok=True)
        plot_cdf(evals, Path(args.plot_dir) / f"cdf-{sname}.png", title=f"{sname}: drawing error CDF")
        res["targets"] = targets(res)
        report["scenes"][sname] = res
        if not args.json:
            print(f"[{sname}] targets: " + ", ".join(f"{k}={'PASS' if v else 'FAIL'}" for k, v in res["targets"].items()))
            print(f"[{sname}] CDF: {Path(args.plot_dir) / f'cdf-{sname}.png'}")
    if args.json:
        json.dump(report, sys.stdout, indent=1)
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())

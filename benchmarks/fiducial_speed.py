#!/usr/bin/env python
"""Accuracy and speed of fiducial (ArUco) registration, per corner-refinement mode.

With a synthetic facade scene (``sitelens synth facade``, docs/SCENE_FORMAT.md), the paper's
protocol: per frame, only ``truth.markers.reference_ids`` markers fit ``H_drawing_from_frame``;
the detected corners of every other detected map marker (the test ids) are mapped through it and
compared to their true ``corners_drawing_m`` → errors in cm (p50/p90/p95/max, fraction < 1 cm).
Also the detected corners against the truth's exact ``corners_px`` (px), ms per frame (median)
with the detect/refine/homography breakdown, and ``localize_fiducial`` with all map markers
(latency median/p90).

Wall times inflate when other work shares the CPU; ``cpu_ms`` (process time of the call, all
OpenCV threads summed) is what the call itself costs, and ``load_avg_1min`` says how busy the
machine was. ``--set FIELD=VALUE`` overrides a :class:`FiducialConf` field.

Without a scene (``--render N``), N 1280×720 frames of a 24-marker board rendered here with exact
corners (4× supersampled ``cv2.warpPerspective``, area-downsampled, blurred, noised) give the
corner errors and timings.

    .venv/bin/python benchmarks/fiducial_speed.py /tmp/scene_default [--json] [--modes edges,subpix]
    .venv/bin/python benchmarks/fiducial_speed.py --render 10 [--json]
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

from sitelens.geo.homography import apply_homography
from sitelens.io.markers import MarkerMap, load_marker_map, marker_map_from_json
from sitelens.register.fiducial import REFINEMENTS, FiducialConf, detect_markers, fit_marker_homography, localize_fiducial

logger = logging.getLogger("fiducial_speed")


def _q(a: list[float] | np.ndarray, qs=(50, 90, 95)) -> dict[str, float | None]:
    a = np.asarray(a, float)
    if a.size == 0:
        return {f"p{q}": None for q in qs} | {"max": None, "n": 0}
    return {f"p{q}": round(float(np.percentile(a, q)), 4) for q in qs} | {"max": round(float(a.max()), 4), "n": int(a.size)}


def evaluate_scene(scene: Path, modes: list[str], max_frames: int | None, overrides: dict[str, Any]) -> dict[str, Any]:
    """The paper's reference/test-marker protocol on every frame of ``scene``, per refinement mode."""
    sc = json.loads((scene / "scene.json").read_text())
    truth = json.loads((scene / "truth.json").read_text())
    mm = load_marker_map(scene / sc.get("markers", "markers.json"))
    ref_ids = {int(i) for i in truth["markers"]["reference_ids"]}
    by_frame = {f["frame"]: f for f in truth["frames"]}
    frames = sc["frames"][:max_frames] if max_frames else sc["frames"]
    images = [(f, cv2.imread(str(scene / f), cv2.IMREAD_COLOR)) for f in frames]
    out: dict[str, Any] = {"scene": str(scene), "frames": len(images), "reference_ids": sorted(ref_ids),
                           "width": int(images[0][1].shape[1]), "height": int(images[0][1].shape[0]), "modes": {}}
    for mode in modes:
        conf = FiducialConf(**(overrides | {"refinement": mode}))
        err_cm, err_px, ms, t_det, t_ref, t_h, lat, cpu = [], [], [], [], [], [], [], []
        err_cm_2 = []  # frames whose fit had at least 2 reference markers
        no_ref = 0
        for f, img in tqdm(images, desc=f"fiducial {mode}", disable=None, file=sys.stderr):
            t0 = time.perf_counter()
            tm: dict[str, float] = {}
            gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            det = {i: q for i, q in detect_markers(gray, mm.dictionary, conf, timings_ms=tm).items()
                   if i in mm.corners_drawing_m}
            t1 = time.perf_counter()
            refs = {i: q for i, q in det.items() if i in ref_ids}
            fit = fit_marker_homography(refs, mm, conf) if refs else None
            t2 = time.perf_counter()
            ms.append((t2 - t0) * 1000)
            t_det.append(tm["detect"]), t_ref.append(tm["refine"]), t_h.append((t2 - t1) * 1000)
            for v in by_frame.get(f, {}).get("markers_visible", []):
                if int(v["id"]) in det:
                    err_px.extend(np.linalg.norm(det[int(v["id"])] - np.asarray(v["corners_px"], float), axis=1))
            if fit is None:
                no_ref += 1
            else:
                H = fit[0]
                for i, q in det.items():
                    if i not in ref_ids:
                        e_i = 100 * np.linalg.norm(apply_homography(H, q) - mm.corners_drawing_m[i], axis=1)
                        err_cm.extend(e_i)
                        if len(fit[3]) >= 2:
                            err_cm_2.extend(e_i)
            c0 = time.process_time()
            reg = localize_fiducial(img, mm, name=f, conf=conf)  # all map markers, as served
            cpu.append((time.process_time() - c0) * 1000)
            lat.append(reg.latency_ms)
        e = np.asarray(err_cm)
        out["modes"][mode] = {
            "test_corner_error_cm": _q(e),
            "fraction_below_1cm": None if e.size == 0 else round(float(np.mean(e < 1.0)), 4),
            "test_corner_error_cm_2plus_reference_markers": _q(err_cm_2),
            "corner_error_px": _q(err_px),
            "frames_without_reference_markers": no_ref,
            "ms_per_frame_median": round(float(np.median(ms)), 2),
            "timings_ms_median": {"detect": round(float(np.median(t_det)), 2), "refine": round(float(np.median(t_ref)), 2),
                                  "homography": round(float(np.median(t_h)), 2)},
            "localize_fiducial_latency_ms": {"median": round(float(np.median(lat)), 2),
                                             "p90": round(float(np.percentile(lat, 90)), 2),
                                             "max": round(float(np.max(lat)), 2)},
            "localize_fiducial_cpu_ms": {"median": round(float(np.median(cpu)), 2),
                                         "p90": round(float(np.percentile(cpu, 90)), 2),
                                         "max": round(float(np.max(cpu)), 2)},
        }
    return out


# ---- a rendered board with exact corners (no scene needed) ----

def board(nx: int = 6, ny: int = 4, size: float = 0.3, gap: float = 0.3) -> MarkerMap:
    """A DICT_4X4_50 board on a 3.8 × 2.6 m drawing (metres, y up)."""
    markers = []
    for j in range(ny):
        for i in range(nx):
            x0, y1 = 0.2 + i * (size + gap), 0.2 + (ny - 1 - j) * (size + gap) + size
            markers.append({"id": j * nx + i, "corners_drawing_m": [[x0, y1], [x0 + size, y1], [x0 + size, y1 - size], [x0, y1 - size]]})
    return marker_map_from_json({"dictionary": "DICT_4X4_50", "markers": markers}, "rendered board")


def render(mm: MarkerMap, H_frame_from_drawing: np.ndarray, rng: np.random.Generator, size=(1280, 720),
           ss: int = 4, noise: float = 2.0, blur: float = 0.7) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """BGR frame and exact corners (px, pixel centres at integers) of ``mm`` seen through ``H_frame_from_drawing``."""
    w, h = size
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, mm.dictionary))
    tex = cv2.resize(rng.normal(0, 20, (h // 16 + 1, w // 16 + 1)).astype(np.float32), (w * ss, h * ss), interpolation=cv2.INTER_CUBIC)
    hi = np.clip(170 + tex, 0, 255)
    A = np.array([[ss, 0, (ss - 1) / 2], [0, ss, (ss - 1) / 2], [0, 0, 1]])
    cell, truth = 24, {}
    for mid, q in mm.corners_drawing_m.items():
        M = (d.markerSize + 2) * cell
        img = cv2.copyMakeBorder(d.generateImageMarker(mid, M, borderBits=1), cell, cell, cell, cell,
                                 cv2.BORDER_CONSTANT, value=255).astype(np.float32)
        src = np.array([[-0.5, -0.5], [M - 0.5, -0.5], [M - 0.5, M - 0.5], [-0.5, M - 0.5]]) + cell
        Hd = cv2.getPerspectiveTransform(src.astype(np.float32), q.astype(np.float32)).astype(float)
        warped = cv2.warpPerspective(img, A @ H_frame_from_drawing @ Hd, (w * ss, h * ss), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
        inside = warped >= 0
        hi[inside] = 20 + 0.8 * warped[inside]
        truth[mid] = apply_homography(H_frame_from_drawing, q)
    lo = cv2.GaussianBlur(cv2.resize(hi, (w, h), interpolation=cv2.INTER_AREA), (0, 0), blur) + rng.normal(0, noise, (h, w))
    return cv2.cvtColor(np.clip(lo, 0, 255).round().astype(np.uint8), cv2.COLOR_GRAY2BGR), truth


def evaluate_rendered(n: int, modes: list[str], overrides: dict[str, Any], seed: int = 0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    mm = board()
    frames = []
    for _ in tqdm(range(n), desc="render", disable=None, file=sys.stderr):
        s = rng.uniform(0.35, 1.0)  # markers of ~25–80 px
        c = np.array([640, 360]) + rng.uniform(-80, 80, 2)
        f = (np.array([[-1.9, -1.3], [1.9, -1.3], [1.9, 1.3], [-1.9, 1.3]]) * 260 * s + c + rng.uniform(-40, 40, (4, 2)) * s)
        H = cv2.getPerspectiveTransform(np.float32([[0, 2.6], [3.8, 2.6], [3.8, 0], [0, 0]]), f.astype(np.float32)).astype(float)
        frames.append(render(mm, H, rng) + (H,))
    out: dict[str, Any] = {"rendered_frames": n, "width": 1280, "height": 720, "markers_per_frame": len(mm.ids), "modes": {}}
    # markers wholly inside the frame (all four exact corners), summed over the frames
    shown = sum(int(np.all((q >= 0) & (q <= [1279, 719]))) for _, truth, _ in frames for q in truth.values())
    for mode in modes:
        conf = FiducialConf(**(overrides | {"refinement": mode}))
        err_px, err_cm, lat, cpu, t_det, t_ref, t_h, found, localized = [], [], [], [], [], [], [], 0, 0
        for img, truth, H_f_d in frames:
            det = detect_markers(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), mm.dictionary, conf)
            found += len(det)
            for i, q in det.items():
                err_px.extend(np.linalg.norm(q - truth[i], axis=1))
            c0 = time.process_time()
            reg = localize_fiducial(img, mm, name="rendered", conf=conf)
            cpu.append((time.process_time() - c0) * 1000)
            lat.append(reg.latency_ms)
            t_det.append(reg.timings_ms["detect"]), t_ref.append(reg.timings_ms["refine"]), t_h.append(reg.timings_ms["homography"])
            if reg.ok:
                localized += 1
                grid = np.array([[u, v] for u in np.linspace(0, 1279, 9) for v in np.linspace(0, 719, 5)])
                true_m = apply_homography(np.linalg.inv(H_f_d), grid)
                err_cm.extend(100 * np.linalg.norm(apply_homography(reg.H_drawing_from_frame, grid) - true_m, axis=1))
        out["modes"][mode] = {"markers_found": found, "markers_shown": shown, "frames_localized": localized,
                              "corner_error_px": _q(err_px), "frame_grid_error_cm": _q(err_cm),
                              "latency_ms": {"median": round(float(np.median(lat)), 2), "p90": round(float(np.percentile(lat, 90)), 2)},
                              "cpu_ms": {"median": round(float(np.median(cpu)), 2), "p90": round(float(np.percentile(cpu, 90)), 2)},
                              "timings_ms_median": {"detect": round(float(np.median(t_det)), 2),
                                                    "refine": round(float(np.median(t_ref)), 2),
                                                    "homography": round(float(np.median(t_h)), 2)}}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", type=Path, help="a synthetic facade scene folder")
    ap.add_argument("--render", type=int, default=0, metavar="N", help="render N frames instead of reading a scene")
    ap.add_argument("--modes", default=",".join(REFINEMENTS), help=f"refinement modes, comma-separated ({', '.join(REFINEMENTS)})")
    ap.add_argument("--frames", type=int, default=None, help="at most this many scene frames")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a FiducialConf field, e.g. --set adaptive_thresh_win_step=20 (repeatable)")
    ap.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads (default: OpenCV's)")
    ap.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    args = ap.parse_args(argv)
    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    fields = {f.name: f for f in dataclasses.fields(FiducialConf)}
    overrides: dict[str, Any] = {}
    for item in args.set:
        key, _, value = item.partition("=")
        if key not in fields or key == "refinement":
            ap.error(f"--set {item}: not a FiducialConf field (one of {', '.join(k for k in fields if k != 'refinement')})")
        overrides[key] = json.loads(value) if value not in ("True", "False") else value == "True"
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in REFINEMENTS]
    if bad:
        ap.error(f"unknown refinement mode(s) {bad}; choose from {', '.join(REFINEMENTS)}")
    if args.scene is not None:
        if not (args.scene / "scene.json").is_file():
            ap.error(f"{args.scene}: not a synthetic scene (no scene.json)")
        res = evaluate_scene(args.scene, modes, args.frames, overrides)
    else:
        res = evaluate_rendered(args.render or 10, modes, overrides)
    res["cpu_threads"] = cv2.getNumThreads()
    res["conf_overrides"] = overrides
    res["load_avg_1min"] = round(os.getloadavg()[0], 2)  # wall times inflate when the CPU is shared
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        print_table(res)
    return 0


def print_table(res: dict[str, Any]) -> None:
    """One line per refinement mode."""
    what = res.get("scene") or f"{res['rendered_frames']} rendered frames"
    print(f"fiducial registration on {what} ({res['width']}x{res['height']}, {res['cpu_threads']} threads, "
          f"load average {res['load_avg_1min']}, overrides {res['conf_overrides']})")
    for mode, r in res["modes"].items():
        px = r["corner_error_px"]
        t = r["timings_ms_median"]
        if "test_corner_error_cm" in r:
            cm = r["test_corner_error_cm"]
            acc = (f"test corners cm p50 {cm['p50']} p90 {cm['p90']} p95 {cm['p95']} max {cm['max']} "
                   f"<1cm {r['fraction_below_1cm']} (≥2 ref markers: max "
                   f"{r['test_corner_error_cm_2plus_reference_markers']['max']}; "
                   f"{r['frames_without_reference_markers']}/{res['frames']} frames without reference markers) | ")
            ms = (f"{r['ms_per_frame_median']} ms/frame, localize {r['localize_fiducial_latency_ms']['median']} ms "
                  f"(cpu {r['localize_fiducial_cpu_ms']['median']} ms)")
        else:
            cm = r["frame_grid_error_cm"]
            acc = (f"{r['frames_localized']}/{res['rendered_frames']} frames localized, markers found "
                   f"{r['markers_found']}/{r['markers_shown']}; frame grid cm p95 {cm['p95']} max {cm['max']} | ")
            ms = f"localize {r['latency_ms']['median']} ms (p90 {r['latency_ms']['p90']}, cpu {r['cpu_ms']['median']} ms)"
        print(f"{mode:9s} {acc}corner px p50 {px['p50']} p95 {px['p95']} max {px['max']} | {ms} "
              f"[detect {t['detect']}, refine {t['refine']}, homography {t['homography']}]")


if __name__ == "__main__":
    sys.exit(main())

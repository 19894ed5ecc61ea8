"""Live-stream benchmark: a synthetic 1280×720 flight offered at 30 fps to a real server on loopback.

Runs, each against ``sitelens serve`` started as a subprocess on 127.0.0.1:

1. one stream, keyframes by the site's registration (``--method``, default ``auto``: fiducial
   markers where seen, else features) + KLT tracking between them (the server's default);
2. ``--streams`` (4) concurrent streams of the same flight, per-stream p50/p95 latency and drops;
3. one stream with the same ``--method`` on every frame (``--every-frame``, no tracking), so
   that the ratio of registered frames/s isolates what tracking buys (``--method features``:
   the paper's way on every frame).

Drawing error is measured against the scene's ``truth.json`` eval points on the facade's main
plane (each registered frame's ``H_drawing_from_frame`` applied to the points' pixels, compared
with their true drawing metres). Prints a table, or one JSON document with ``--json``.

    .venv/bin/python benchmarks/live.py [--scene DIR] [--frames 120] [--fps 30] [--json]

Targets (issue 3): one stream ≥ 15 registered frames/s, p95 latency ≤ 150 ms, p95 drawing
error ≤ 10 cm. The issue's "four streams served fairly with bounded latency" states no bound,
so it is not checked: the concurrent run's worst per-stream p95 server latency and its
slowest/fastest registered-frames/s ratio are reported (``concurrent_fairness``) to judge it by.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sitelens.stream_client import open_source, replay  # noqa: E402


def log(*a) -> None:
    print(*a, file=sys.stderr, flush=True)


def make_scene(out: Path, frames: int, fps: float, seed: int) -> Path:
    if (out / "scene.json").is_file():
        return out
    log(f"writing a synthetic scene of {frames} frames at {fps:g} fps to {out} ...")
    subprocess.run([sys.executable, "-m", "sitelens", "synth", "facade", str(out), "--frames", str(frames),
                    "--duration", str(frames / fps), "--seed", str(seed)], check=True, cwd=REPO,
                   stdout=subprocess.DEVNULL)
    return out


def start_server(site_dir: Path, extra: list[str]) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, "-m", "sitelens", "serve", str(site_dir), "--port", "0", *extra],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()
    m = re.search(r"http://127\.0\.0\.1:(\d+)", line)
    if not m:
        proc.kill()
        raise RuntimeError(f"the server did not start: {line!r}")
    url = m.group(0)
    for _ in range(300):
        try:
            urllib.request.urlopen(url + "/api/health", timeout=1)
            break
        except OSError:
            time.sleep(0.1)
    return proc, url


def stop_server(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()


def errors_cm(results: list[dict], truth: dict) -> np.ndarray:
    """Drawing errors (cm) of every main-plane eval point of every registered frame."""
    from sitelens.geo.homography import apply_homography

    by_name = {f["frame"]: f for f in truth["frames"]}
    out = []
    for r in results:
        reg = r["registration"]
        t = by_name.get(r["name"])
        if not reg.get("ok") or t is None:
            continue
        pts = [p for p in t["eval_points"] if p.get("on_main_plane")]
        if not pts:
            continue
        px = np.array([p["px"] for p in pts], float)
        dm = np.array([p["drawing_m"] for p in pts], float)
        est = apply_homography(np.array(reg["H_drawing_from_frame"], float), px)
        out.append(100 * np.linalg.norm(est - dm, axis=1))
    return np.concatenate(out) if out else np.array([])


def pct(a, q):
    a = np.asarray(a, float)
    return None if a.size == 0 else round(float(np.percentile(a, q)), 2)


def run_streams(url: str, token: str, frames, fps: float, n: int, truth: dict) -> list[dict]:
    ws = url.replace("http://", "ws://") + "/api/sites/{site}/stream"

    async def all_streams():
        return await asyncio.gather(*[
            replay(ws.format(site=SITE[0]) + f"?flight=bench-{i}", frames, fps, token=token, keep_results=True)
            for i in range(n)])

    out = []
    for summary, results in asyncio.run(all_streams()):
        e = errors_cm(results, truth)
        d = summary.to_json()
        d.pop("followups", None)
        d.update(error_cm_p50=pct(e, 50), error_cm_p95=pct(e, 95), error_points=int(e.size))
        out.append(d)
    return out


SITE = [""]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, help="a synthetic scene (default: write one into --work)")
    ap.add_argument("--work", type=Path, default=REPO / "benchmarks" / ".cache")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--streams", type=int, default=4)
    ap.add_argument("--keyframe-interval", type=int, default=10)
    ap.add_argument("--method", default="auto", choices=("auto", "features", "fiducial"),
                    help="keyframe method of the tracking runs (default auto: fiducial where markers are seen)")
    ap.add_argument("--skip-every", action="store_true", help="skip the --method-on-every-frame run")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from sitelens.server.auth import create_token
    from sitelens.register.scene import site_from_scene

    args.work.mkdir(parents=True, exist_ok=True)
    scene = args.scene or make_scene(args.work / f"live-scene-{args.frames}-{args.fps:g}-s{args.seed}", args.frames,
                                     args.fps, args.seed)
    truth = json.loads((scene / "truth.json").read_text())
    site_dir = Path(tempfile.mkdtemp(prefix="site-", dir=args.work)) / "site"
    site = site_from_scene(scene, site_dir)
    SITE[0] = site.config.name
    token = create_token(site, "operator")
    from sitelens.register.pipeline import Registrar
    Registrar(site).warm_up()          # build the reference database cache once, outside the timings
    site.close()
    frames, fps = open_source(scene, fps=args.fps, max_frames=args.frames)
    warm = frames[:8]
    report: dict = {"scene": str(scene), "frames": len(frames), "fps_offered": fps, "cpu_count": os.cpu_count(),
                    "keyframe_interval": args.keyframe_interval, "keyframe_method": args.method,
                    "every_frame_method": args.method,
                    "size": "{width}x{height}".format(**json.loads((scene / "camera.json").read_text()))}

    proc, url = start_server(site_dir, ["--keyframe-interval", str(args.keyframe_interval), "--method", args.method])
    try:
        log("warm-up ...")
        run_streams(url, token, warm, fps, 1, truth)
        log(f"one stream, {args.method} on keyframes + KLT tracking ...")
        report["track"] = run_streams(url, token, frames, fps, 1, truth)[0]
        log(f"{args.streams} concurrent streams ...")
        report["concurrent"] = run_streams(url, token, frames, fps, args.streams, truth)
    finally:
        stop_server(proc)
    if not args.skip_every:
        proc, url = start_server(site_dir, ["--every-frame", "--method", args.method])
        try:
            log(f"one stream, {args.method} on every frame ...")
            run_streams(url, token, warm, fps, 1, truth)
            report["every_frame"] = run_streams(url, token, frames, fps, 1, truth)[0]
        finally:
            stop_server(proc)
        e = report["every_frame"]["registered_per_s"]
        report["ratio_registered_per_s"] = round(report["track"]["registered_per_s"] / e, 2) if e else None
    conc = report["concurrent"]
    lat95 = [c["server_latency_ms_p95"] for c in conc if c["server_latency_ms_p95"] is not None]
    rate = [c["registered_per_s"] for c in conc]
    report["concurrent_fairness"] = {      # reported, not a target: the issue states no bound
        "streams": len(conc),
        "server_latency_ms_p95_max": max(lat95) if lat95 else None,
        "registered_per_s_min_over_max": round(min(rate) / max(rate), 3) if rate and max(rate) > 0 else None,
    }
    t = report["track"]
    report["targets"] = {
        "registered_per_s>=15": t["registered_per_s"] >= 15,
        "latency_ms_p95<=150": (t["server_latency_ms_p95"] or 1e9) <= 150,
        "error_cm_p95<=10": (t["error_cm_p95"] if t["error_cm_p95"] is not None else 1e9) <= 10,
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    rows = [("one stream (track)", t)] + [(f"concurrent #{i}", c) for i, c in enumerate(report["concurrent"])]
    if "every_frame" in report:
        rows.append((f"one stream ({args.method} every frame)", report["every_frame"]))
    print(f"live benchmark: {report['frames']} frames {report['size']} offered at {fps:g} fps, "
          f"{report['cpu_count']} CPUs, keyframes by {args.method} every {args.keyframe_interval} frames")
    print(f"{'run':36s} {'reg/s':>6s} {'reg%':>6s} {'lat p50':>8s} {'lat p95':>8s} {'rtt p95':>8s} "
          f"{'err p50':>8s} {'err p95':>8s} {'drop c+s':>9s} methods")

    def num(v, digits: int) -> str:     # a figure, or n/a when there is none (never 0)
        return f"{'n/a':>8s}" if v is None else f"{v:8.{digits}f}"

    for name, r in rows:
        print(f"{name:36s} {r['registered_per_s']:6.1f} {100 * r['registered_fraction']:5.1f}% "
              f"{num(r['server_latency_ms_p50'], 1)} {num(r['server_latency_ms_p95'], 1)} "
              f"{num(r['rtt_latency_ms_p95'], 1)} {num(r['error_cm_p50'], 2)} {num(r['error_cm_p95'], 2)} "
              f"{r['dropped_client']:5d}+{r['dropped_server']:<3d} {r['methods']}")
    if "ratio_registered_per_s" in report:
        ratio = report["ratio_registered_per_s"]
        print(f"tracking vs {args.method} on every frame: "
              f"{'n/a' if ratio is None else f'{ratio}x'} the registered frames/s")
    f = report["concurrent_fairness"]
    worst = "n/a" if f["server_latency_ms_p95_max"] is None else f"{f['server_latency_ms_p95_max']:.1f} ms"
    spread = "n/a" if f["registered_per_s_min_over_max"] is None else f"{f['registered_per_s_min_over_max']}"
    print(f"{f['streams']} concurrent streams (reported, no bound checked): worst p95 server latency {worst}, "
          f"slowest/fastest registered frames/s {spread}")
    print("targets: " + ", ".join(f"{k} {'PASS' if v else 'FAIL'}" for k, v in report["targets"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())

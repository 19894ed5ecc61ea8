"""The live loop of ``make demo``: server on loopback, the synthetic flight replayed, a screenshot.

:func:`run_live_demo` starts the edge server (:func:`sitelens.server.runner.serve_in_background`)
on 127.0.0.1, opens the live page in Debian's chromium (Playwright), replays the scene's flight
through the stream client as a drone would (real time at ``fps``, tokens, freshest frame wins),
annotates on the page like an engineer (a click on the drawing where the drone looks), asks for a
close-up of that spot (a follow-up, planned by :mod:`sitelens.server.followups`), takes a
screenshot of the page, and exports the annotations as BCF 2.1 / 3.0 and GeoJSON.

Everything it reports is measured in this run; without chromium it says so and makes no picture.
"""
from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

from sitelens.server.browser import CHROMIUM, CHROMIUM_ARGS

logger = logging.getLogger(__name__)



def _get(url: str, token: str) -> bytes:
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return r.read()


def _post(url: str, token: str, body: dict[str, Any]) -> dict[str, Any]:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST",
                                 headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read())


def _spot_in_view(reg: dict[str, Any], info: dict[str, float]) -> tuple[float, float] | None:
    """A drawing point (metres) that the frame of ``reg`` shows and the drawing contains, or None."""
    from shapely.geometry import Polygon, box

    corners = reg.get("corners_drawing_m")
    if not reg.get("ok") or not corners:
        return None
    w_m, h_m = info["width_px"] / info["px_per_m"], info["height_px"] / info["px_per_m"]
    seen = Polygon(corners).buffer(0).intersection(box(0.6, 0.5, w_m - 0.6, h_m - 0.5))
    if seen.is_empty or seen.area < 0.5:
        return None
    p = seen.representative_point()
    return float(p.x), float(p.y)


def _open_site(site_dir: Path, scene_dir: Path):
    from sitelens.site import Site

    if (site_dir / "site.json").is_file():
        return Site.open(site_dir)
    from sitelens.register.scene import site_from_scene

    return site_from_scene(scene_dir, site_dir)


def run_live_demo(site_dir: str | Path, scene_dir: str | Path, out_dir: str | Path, *,
                  fps: float | None = None, max_frames: int | None = None, screenshot: bool = True,
                  max_duration_s: float = 40.0) -> dict[str, Any]:
    """Run the live loop on ``scene_dir``'s flight against ``site_dir`` (made from the scene if absent).

    ``fps``: the replay rate (default: the scene's, at most 10 frames/s, and fast enough that the
    replay lasts at most ``max_duration_s``; the server's flow control drops what it cannot take);
    ``max_frames``: replay only the first frames. Writes into ``out_dir``: ``live.png`` (the page), ``stream.json`` (the
    replay's summary), ``annotations.bcfzip`` (2.1), ``annotations-bcf30.bcfzip``,
    ``annotations.geojson``. Returns those paths and the measured figures.
    """
    from sitelens.server.auth import create_token
    from sitelens.server.runner import serve_in_background
    from sitelens.stream_client import open_source, replay

    site_dir, scene_dir, out_dir = Path(site_dir), Path(scene_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    site = _open_site(site_dir, scene_dir)
    name = site.config.name
    info = {"px_per_m": site.config.px_per_m, "width_px": site.config.width_px, "height_px": site.config.height_px}
    operator = create_token(site, "operator", label="demo")
    viewer = create_token(site, "viewer", label="demo")
    site.close()

    frames, scene_fps = open_source(scene_dir, None, None, max_frames)
    fps = float(fps or max(min(scene_fps, 10.0), len(frames) / max_duration_s))
    url, stop = serve_in_background([site_dir])
    ws_url = url.replace("http://", "ws://") + f"/api/sites/{name}/stream"
    result: dict[str, Any] = {"url": url, "site": name, "frames": len(frames), "fps_offered": fps, "notes": []}
    replay_out: dict[str, Any] = {}

    def run_replay() -> None:
        try:
            replay_out["summary"], _ = asyncio.run(replay(ws_url, frames, fps, token=operator))
        except Exception as e:
            replay_out["error"] = f"{type(e).__name__}: {e}"

    pw = browser = page = None
    try:
        if screenshot and CHROMIUM.exists():
            from playwright.sync_api import sync_playwright

            try:
                pw = sync_playwright().start()
                browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
                page = browser.new_page(viewport={"width": 1500, "height": 950})
                page.goto(f"{url}/sites/{name}/live?token={operator}")
                page.wait_for_selector("body[data-ready='1']", timeout=30000)
                page.wait_for_selector("#conn.live", timeout=30000)
            except Exception as e:  # no picture, said so; the stream is still measured
                logger.warning("the live page could not be opened in chromium: %s", e)
                result["notes"].append(f"the live page could not be opened in chromium: {type(e).__name__}: {e}")
                page = None
        elif screenshot:
            result["notes"].append(f"{CHROMIUM} not found: no screenshot of the live page")
        t0 = time.perf_counter()
        th = threading.Thread(target=run_replay, name="demo-replay", daemon=True)
        th.start()
        def annotate() -> bool:
            """Annotate where the drone looks now, and ask for a close-up there; False when nothing is seen yet."""
            latest = json.loads(_get(f"{url}/api/sites/{name}/live/latest", viewer)).get("latest")
            spot = None if not latest else _spot_in_view(latest["registration"], info)
            if spot is None:
                return False
            x, y = spot
            if page is not None:  # as an engineer would: a click on the drawing where the drone looks
                page.check("input[name=mode][value=point]")
                page.fill("#label", "crack")
                page.fill("#note", "hairline crack seen live; re-image closer")
                box = page.locator("#overlay").bounding_box()
                page.mouse.click(box["x"] + x * info["px_per_m"] / info["width_px"] * box["width"],
                                 box["y"] + (info["height_px"] - y * info["px_per_m"]) / info["height_px"] * box["height"])
            else:
                _post(f"{url}/api/sites/{name}/annotations", operator,
                      {"label": "crack", "note": "hairline crack seen live", "drawing_m": [x, y]})
            fu = _post(f"{url}/api/sites/{name}/followups", operator,
                       {"region_drawing_m": [x - 0.5, y - 0.4, x + 0.5, y + 0.4], "gsd_cm_per_px": 0.2,
                        "note": "close-up of the crack"})
            result["followup"] = {k: fu.get(k) for k in ("id", "region_drawing_m", "gsd_cm_per_px", "status", "plan")}
            return True

        annotated = False
        while th.is_alive():
            th.join(timeout=0.25)
            if not annotated and time.perf_counter() - t0 >= 0.5 * len(frames) / fps:
                annotated = annotate()
        if not annotated and "error" not in replay_out and not annotate():
            result["notes"].append("no frame of the flight registered onto the drawing: nothing to annotate")
        if "error" in replay_out:
            raise RuntimeError(f"stream replay failed: {replay_out['error']}")
        summary = replay_out["summary"]
        (out_dir / "stream.json").write_text(json.dumps(summary.to_json(), indent=1))
        result["stream"] = summary.to_json()
        result["stream_json"] = str(out_dir / "stream.json")
        if page is not None:
            try:
                page.wait_for_function("Number(document.body.dataset.annotations) >= 1", timeout=10000)
            except Exception:
                result["notes"].append("the page did not show the annotation within 10 s")
            time.sleep(0.5)  # let the last frame image load
            shot = out_dir / "live.png"
            page.screenshot(path=str(shot), full_page=True)
            result["screenshot"] = str(shot)
            result["page_registrations"] = int(page.evaluate("document.body.dataset.registrations"))
            result["page_footprints"] = int(page.evaluate("document.querySelectorAll('#trail polygon').length"))
        for fname, path in (("annotations.bcfzip", "annotations.bcfzip?version=2.1"),
                            ("annotations-bcf30.bcfzip", "annotations.bcfzip?version=3.0"),
                            ("annotations.geojson", "annotations.geojson")):
            (out_dir / fname).write_bytes(_get(f"{url}/api/sites/{name}/{path}", viewer))
            result[fname.replace(".", "_").replace("-", "_")] = str(out_dir / fname)
        anns = json.loads(_get(f"{url}/api/sites/{name}/annotations", viewer))
        result["annotations"] = len(anns)
        fus = json.loads(_get(f"{url}/api/sites/{name}/followups", viewer))
        result["followups"] = [{"id": f["id"], "status": f["status"], "closed_by_frame": f["closed_by_frame"]} for f in fus]
        result.update(registered_fraction=summary.registered_fraction, registered_per_s=summary.registered_per_s,
                      rtt_latency_ms_p50=summary.rtt_latency_ms_p50, rtt_latency_ms_p95=summary.rtt_latency_ms_p95,
                      server_latency_ms_p95=summary.server_latency_ms_p95,
                      dropped=summary.dropped_client + summary.dropped_server)
    finally:
        if browser is not None:
            browser.close()
        if pw is not None:
            pw.stop()
        stop()
    (out_dir / "live.json").write_text(json.dumps(result, indent=1, default=str))
    return result

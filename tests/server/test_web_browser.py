"""A real browser on the live page while a replayed stream runs (Playwright driving Debian's chromium).

Two pages at once — an operator's and a viewer's — must both see the footprints arrive, the
frame warped onto the drawing, an annotation made on the other page, and a follow-up that a
later frame of the flight closes.
"""
from __future__ import annotations

import asyncio
import os
import re
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

from sitelens.geo.homography import apply_homography

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]

pytestmark = pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed (make setup)")


def _replay(url: str, jpegs: list[bytes], fps: float, token: str, out: dict) -> None:
    from sitelens.stream_client import SourceFrame, replay

    frames = [SourceFrame(index=i, name=f"frames/f{i:04d}.jpg", t_s=i / fps, load=lambda b=b: b)
              for i, b in enumerate(jpegs)]
    try:
        out["summary"], _ = asyncio.run(replay(url, frames, fps, token=token))
    except Exception as e:  # reported by the test, not swallowed
        out["error"] = e


def _drawing_point(page, x_m: float, y_m: float, info: dict) -> tuple[float, float]:
    """Screen position of a drawing point (metres) on the page's overlay."""
    box = page.locator("#overlay").bounding_box()
    u = x_m * info["px_per_m"] / info["width_px"]
    v = (info["height_px"] - y_m * info["px_per_m"]) / info["height_px"]
    return box["x"] + u * box["width"], box["y"] + v * box["height"]


def test_two_viewers_see_footprints_annotations_and_followups(site, tokens, flight, jpegs, settings, tmp_path):
    from playwright.sync_api import sync_playwright

    from sitelens.server.runner import serve_in_background

    url, stop = serve_in_background([site.root], settings=settings)
    ws_url = url.replace("http://", "ws://") + "/api/sites/demo/stream"
    info = {"px_per_m": site.config.px_per_m, "width_px": site.config.width_px, "height_px": site.config.height_px}
    replay_out: dict = {}
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=ARGS)
            ctx_op = browser.new_context(viewport={"width": 1400, "height": 900})
            ctx_view = browser.new_context(viewport={"width": 1200, "height": 800})
            op, viewer = ctx_op.new_page(), ctx_view.new_page()
            errors: list[str] = []
            for pg in (op, viewer):
                pg.on("pageerror", lambda e: errors.append(str(e)))
            op.goto(f"{url}/sites/demo/live?token={tokens['operator']}")
            viewer.goto(f"{url}/sites/demo/live?token={tokens['viewer']}")
            for pg in (op, viewer):
                pg.wait_for_selector("body[data-ready='1']", timeout=15000)
                pg.wait_for_selector("#conn.live", timeout=15000)

            # before the flight: ask for a close-up of a region that later frames see at ~1.3 cm/px (asked: 2 cm/px)
            op.check("input[name=mode][value=followup]")
            op.fill("#gsd", "2")
            x0, y0 = _drawing_point(op, 11.2, 7.4, info)
            x1, y1 = _drawing_point(op, 12.2, 6.5, info)
            op.mouse.move(x0, y0)
            op.mouse.down()
            op.mouse.move((x0 + x1) / 2, (y0 + y1) / 2)
            op.mouse.move(x1, y1)
            op.mouse.up()
            viewer.wait_for_selector("#followups rect.followup", timeout=10000)
            t = threading.Thread(target=_replay, args=(ws_url, jpegs, 6.0, tokens["operator"], replay_out))
            t.start()
            # footprints arrive on both pages
            for pg in (op, viewer):
                pg.wait_for_function("document.querySelectorAll('#trail polygon').length >= 3", timeout=20000)
            # annotate a drawing point on the operator's page: the viewer's page shows it too
            op.check("input[name=mode][value=point]")
            op.fill("#label", "crack")
            op.fill("#note", "hairline, by the window sill")
            cx, cy = _drawing_point(op, 5.0, 4.0, info)
            op.mouse.click(cx, cy)
            viewer.wait_for_function("document.body.dataset.annotations === '1'", timeout=10000)
            assert viewer.locator("#ann-list li b").first.inner_text() == "crack"
            # annotate on the frame panel at a frame pixel: mapped through that frame's homography
            op.wait_for_function("state.frameShown && state.frameShown.ok", timeout=10000)
            shown = op.evaluate("state.frameShown")
            fbox = op.locator("#frame").bounding_box()
            op.mouse.click(fbox["x"] + fbox["width"] * 0.5, fbox["y"] + fbox["height"] * 0.5)
            viewer.wait_for_function("document.body.dataset.annotations === '2'", timeout=10000)
            # a viewer may not annotate: its page is read-only and says why (it offered the form,
            # and every click was a 403)
            assert viewer.locator("#ro-note").is_visible() and not op.locator("#ro-note").is_visible()
            assert viewer.locator("#label").is_disabled() and not op.locator("#label").is_disabled()
            vx, vy = _drawing_point(viewer, 8.0, 8.0, info)
            viewer.mouse.click(vx, vy)
            viewer.wait_for_timeout(500)
            assert viewer.evaluate("document.body.dataset.annotations") == "2"
            assert "403" not in viewer.locator("#message").inner_text()

            t.join(timeout=60)
            assert not t.is_alive() and "error" not in replay_out, replay_out
            summary = replay_out["summary"]
            assert summary.registered >= 0.8 * len(jpegs), summary
            # the follow-up was closed by a later frame, and both pages show it closed
            for pg in (op, viewer):
                pg.wait_for_selector("#followups rect.followup.closed", timeout=10000)
            n_trail = op.evaluate("document.querySelectorAll('#trail polygon').length")
            assert n_trail >= 10
            # the frame drawn warped is the latest one shown when it registered, else none is
            op.wait_for_function("!state.loading && !state.pendingFrame", timeout=10000)
            shown_ok = op.evaluate("state.frameShown.ok")
            vis = op.evaluate("getComputedStyle(document.getElementById('warped')).visibility")
            assert vis == ("visible" if shown_ok else "hidden"), (shown_ok, vis)
            if shown_ok:
                assert op.evaluate("document.getElementById('warped').style.transform").startswith("matrix3d(")
            assert int(op.evaluate("document.body.dataset.registrations")) >= summary.registered * 0.8
            # frames the sender skipped (stale, no token) or the server dropped: the page counts them
            dropped = summary.dropped_client + summary.dropped_server
            op.wait_for_function(f"Number(document.getElementById('ndropped').textContent) === {dropped}",
                                 timeout=10000)
            # ... from the flight's counters in the events (the tooltip exists only once they came)
            assert re.search(r"by the server; \d+ received$", op.locator("#ndropped").get_attribute("title"))
            shot = tmp_path / "live.png"
            op.screenshot(path=str(shot), full_page=True)
            if os.environ.get("SITELENS_SCREENSHOT_DIR"):
                shutil.copy(shot, Path(os.environ["SITELENS_SCREENSHOT_DIR"]) / "live.png")
            assert shot.stat().st_size > 20000
            assert not errors, errors
            browser.close()
    finally:
        stop()

    from sitelens.store import AnnotationRow, FollowupRow

    with site.store.session() as s:
        anns = s.query(AnnotationRow).order_by(AnnotationRow.id).all()
        fu = s.query(FollowupRow).one()
        assert len(anns) == 2 and fu.status == "closed" and fu.closed_by_frame
        # the click on the drawing landed where it was aimed (one display pixel ≈ 3 cm here)
        assert abs(anns[0].x_m - 5.0) < 0.06 and abs(anns[0].y_m - 4.0) < 0.06
        # the click on the frame: its pixel mapped through the frame's registration, checked against truth
        a = anns[1]
        # (the frame shown may have moved on between reading it and the click: take the one posted)
        assert a.frame.startswith("frames/f") and a.frame_px is not None
        index = int(re.findall(r"\d+", a.frame)[-1])
        assert abs(index - shown["index"]) <= 3
        truth = apply_homography(flight.H_drawing_from_frame[index], np.array([a.frame_px]))[0]
        assert np.hypot(a.x_m - truth[0], a.y_m - truth[1]) < 0.05
        assert a.snapshot  # the frame crop kept as the annotation's snapshot


def test_a_failed_frame_leaves_no_picture_warped_and_a_refused_feed_says_so(site, tokens, jpegs, settings):
    """The latest frame failed: the drawing shows no earlier frame's picture as if it were this
    one (it stayed, and a resize moved it to where the failed frame has no place). A feed refused
    at the handshake (an HTTP 403, which the page sees as a close 1006) says "refused" and stops,
    instead of "reconnecting…" every second for ever."""
    from playwright.sync_api import sync_playwright

    from sitelens.server.runner import serve_in_background

    url, stop = serve_in_background([site.root], settings=settings)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.route("**/flights/*/frames/*.jpg*", lambda r: r.fulfill(body=jpegs[0], content_type="image/jpeg"))
            page.goto(f"{url}/sites/demo/live?token={tokens['operator']}")
            page.wait_for_selector("body[data-ready='1']", timeout=15000)
            page.wait_for_selector("#conn.live", timeout=15000)
            h, w = 720, 1280
            ok = {"ok": True, "status": "ok", "method": "features", "frame": "f0", "width": w, "height": h,
                  "H_drawing_from_frame": [[0.01, 0, 2.0], [0, -0.01, 9.0], [0, 0, 1]],
                  "corners_drawing_m": [[2, 9], [14.8, 9], [14.8, 1.8], [2, 1.8]]}
            bad = {"ok": False, "status": "too_few_inliers", "reason": "12 inliers", "method": "features",
                   "frame": "f1", "width": w, "height": h, "H_drawing_from_frame": None}
            for i, reg in enumerate((ok, bad)):
                page.evaluate("([i, reg]) => onRegistration({type: 'registration', flight_id: 1, index: i, "
                              "registration: reg, latency_ms: 5, frame_url: `/api/sites/demo/flights/1/frames/${i}.jpg`})",
                              [i, reg])
                page.wait_for_function(f"state.frameShown && state.frameShown.index === {i} && !state.loading")
                vis = page.evaluate("getComputedStyle(document.getElementById('warped')).visibility")
                assert vis == ("visible" if reg["ok"] else "hidden"), (i, vis)
            page.set_viewport_size({"width": 900, "height": 900})
            page.wait_for_timeout(200)
            assert page.evaluate("getComputedStyle(document.getElementById('warped')).visibility") == "hidden"

            # the feed refused: the socket closes before it opens, and the site answers 403
            page.route_web_socket("**/live*", lambda ws: ws.close())
            page.route(f"**/api/sites/demo?*", lambda r: r.fulfill(status=403, content_type="application/json",
                                                                     body='{"detail": "token revoked"}'))
            page.route("**/api/sites/demo", lambda r: r.fulfill(status=403, content_type="application/json",
                                                                body='{"detail": "token revoked"}'))
            page.evaluate("connect()")
            page.wait_for_function("document.getElementById('conn').textContent.startsWith('refused')", timeout=10000)
            assert "token revoked" in page.locator("#conn").inner_text()
            assert not errors, errors
            browser.close()
    finally:
        stop()

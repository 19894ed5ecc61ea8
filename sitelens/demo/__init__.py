"""``sitelens demo``: the whole job on an embedded default, with nothing to download.

1. synthesise a facade scene with exact ground truth (``sitelens synth facade``),
2. set up its site (drawing, georeference, references, marker map),
3. register the flight with each method and measure it (error CDFs, footprints on the drawing),
4. the live loop: server on loopback, the flight replayed through ``sitelens stream``, a
   screenshot of the live page,
5. a reconstruction of a small photo set, a volume measurement of a synthetic scan, and a
   synthetic photo log against its IFC plan and schedule (``sitelens progress``),

and write ``OUT/report.html`` that shows it all. Each stage's failure is reported in the
report and makes the command exit non-zero; it never hides behind a made-up figure.
"""
from __future__ import annotations

import html
import json
import logging
import os
import shutil
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from sitelens.errors import InputError
from sitelens.outdir import check_out_dir, folder_lock, replace_dir, work_dir

MARKER = ".sitelens-demo"   # marks a demo output folder, which a later run may replace
REPOINTED = (".json", ".html", ".csv", ".txt")   # files whose paths into the build folder are made OUT's
MAX_FRAMES = 10_000         # sitelens.synth.facade.MAX_FRAMES (not imported here: cv2 and open3d come with it)

logger = logging.getLogger(__name__)


@dataclass
class Stage:
    name: str
    ok: bool
    seconds: float
    summary: dict[str, Any] = field(default_factory=dict)
    error: str | None = None


def _say(msg: str) -> None:
    print(f"[demo] {msg}", file=sys.stderr, flush=True)


def _run(stages: list[Stage], name: str, fn: Callable[[], dict[str, Any]]) -> dict[str, Any] | None:
    _say(f"{name} ...")
    t0 = time.perf_counter()
    try:
        summary = fn() or {}
    except Exception as e:  # reported in the report and in the exit code
        logger.debug("stage %s failed", name, exc_info=True)
        stages.append(Stage(name, False, time.perf_counter() - t0, error=f"{type(e).__name__}: {e}"))
        _say(f"{name} FAILED: {type(e).__name__}: {e}")
        if logger.isEnabledFor(logging.INFO):
            traceback.print_exc()
        return None
    dt = time.perf_counter() - t0
    stages.append(Stage(name, True, dt, summary))
    _say(f"{name} done in {dt:.1f} s")
    return summary


def _is_demo(d: Path) -> bool:
    """Whether ``d`` is a folder ``sitelens demo`` wrote (its marker file), which a later run replaces."""
    return (d / MARKER).is_file()


def check_args(frames: int, seed: int) -> None:
    """InputError naming the option the demo cannot run with (before anything is written)."""
    if not isinstance(frames, int) or isinstance(frames, bool) or not 2 <= frames <= MAX_FRAMES:
        raise InputError(f"--frames: a whole number of frames in 2..{MAX_FRAMES}, got {frames}")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise InputError(f"--seed: a whole number of 0 or more, got {seed}")


def run_demo(out: Path, *, frames: int = 120, seed: int = 0, live: bool = True, extras: bool = True) -> tuple[Path, bool]:
    """Run the demo into ``out``; returns (report path, all stages ok).

    Built in a temp folder beside ``out`` and swapped in whole at the end (``outdir``): an
    existing ``out`` is replaced only where an earlier demo wrote it (its ``MARKER``); anything
    else is an InputError, with nothing written. A symlinked ``out`` is written through."""
    out = Path(out)
    if out.name in ("", ".", ".."):     # name the folder itself
        out = out.resolve()
    check_args(frames, seed)
    check_out_dir(out, _is_demo, "sitelens demo")
    with folder_lock(out):
        work = work_dir(out)
        try:
            ok = _build(work, frames=frames, seed=seed, live=live, extras=extras)
            _repoint(work, Path(os.path.realpath(out)) if out.is_symlink() else out)
            check_out_dir(out, _is_demo, "sitelens demo")      # again: files put there while this ran
            replace_dir(work, out)
        except BaseException:
            shutil.rmtree(work, ignore_errors=True)
            raise
    return out / "report.html", ok


def _repoint(work: Path, final: Path) -> None:
    """Paths into the build folder that the stages wrote (results, report, cameras.json, ...)
    name ``final``, where it is about to be renamed (beside it: only the name differs)."""
    pairs = {work.name: final.name, json.dumps(work.name)[1:-1]: json.dumps(final.name)[1:-1],
             html.escape(work.name): html.escape(final.name)}
    inside = str(work.resolve())
    for p in work.rglob("*"):
        if p.is_symlink():       # a model's images/ link to its photos: to where they will be
            t = os.readlink(p)
            if t == inside or t.startswith(inside + os.sep):
                p.unlink()
                p.symlink_to(str(final.parent.resolve() / final.name) + t[len(inside):])
            continue
        if p.suffix.lower() not in REPOINTED or not p.is_file():
            continue
        text = p.read_text(errors="surrogateescape")
        if any(a in text for a in pairs):
            for a, b in pairs.items():
                text = text.replace(a, b)
            p.write_text(text, errors="surrogateescape")


def _build(out: Path, *, frames: int, seed: int, live: bool, extras: bool) -> bool:
    """Every stage into ``out`` (the build folder); whether all went well."""
    (out / MARKER).write_text("written by `sitelens demo`; the next demo run replaces this folder\n")
    scene = out / "scene"
    stages: list[Stage] = []
    results: dict[str, Any] = {}

    def synth() -> dict[str, Any]:
        from sitelens.synth.facade import synth_facade

        synth_facade(scene, seed=seed, frames=frames)
        return {"scene": str(scene), "frames": frames}

    if _run(stages, "synthesise facade scene", synth) is None:
        _write_report(out, stages, results)
        return False

    def setup() -> dict[str, Any]:
        from sitelens.register.scene import scene_site
        from sitelens.store import MarkerRow, ReferenceRow

        site = scene_site(scene)
        with site.store.session() as s:
            n_ref, n_mk = s.query(ReferenceRow).count(), s.query(MarkerRow).count()
        return {"site": str(site.root), "references": n_ref, "markers": n_mk}

    _run(stages, "set up the site", setup)

    from sitelens.register.evaluate import plot_cdf
    from sitelens.register.footprints import write_footprints

    evals = []
    for method in ("gps", "fiducial", "features", "auto"):
        def ev(method: str = method) -> dict[str, Any]:
            from sitelens.register.evaluate import evaluate_scene
            from sitelens.register.scene import scene_site

            r = evaluate_scene(scene, method)
            evals.append(r)
            site = scene_site(scene)
            fp = write_footprints(out / f"footprints-{method}.png", site.drawing(), site.config.px_per_m,
                                  _thin([g for g in r.registrations if g.ok], 30))
            results[method] = r.to_json()
            results[method]["footprints"] = fp.name
            return {"registered": f"{r.registered}/{r.frames}", "p95_cm": round(r.total.p95_cm, 2),
                    "ms_per_frame": round(r.ms_per_frame_median, 1)}
        _run(stages, f"register the flight: {method}", ev)
    if evals:
        plot_cdf(evals, out / "cdf.png")
        for e in evals:
            plot_cdf([e], out / f"cdf-{e.method}.png", title=f"{e.method}: drawing error CDF")

    if live:
        def live_demo() -> dict[str, Any]:
            from sitelens.server.demo import run_live_demo

            return run_live_demo(scene / "site", scene, out / "live")
        results["live"] = _run(stages, "live server + stream replay + screenshot", live_demo)

    if extras:
        def recon() -> dict[str, Any]:
            from sitelens.demo.reconstruct import run_demo as recon_demo

            return recon_demo(out / "reconstruction")
        results["reconstruction"] = _run(stages, "reconstruct a small photo set", recon)

        def vol() -> dict[str, Any]:
            from sitelens.demo.volume import run_demo as vol_demo

            return vol_demo(out / "volume")
        results["volume"] = _run(stages, "measure a synthetic scan's volumes", vol)

        def prog() -> dict[str, Any]:
            from sitelens.demo.progress import run_demo as progress_demo

            return progress_demo(out / "progress")
        results["progress"] = _run(stages, "as-planned IFC against a GPS-aligned photo log", prog)

    (out / "results.json").write_text(json.dumps({"stages": [s.__dict__ for s in stages], "results": results},
                                                 indent=1, default=str))
    _write_report(out, stages, results)
    return all(s.ok for s in stages)


def _thin(items: list, n: int) -> list:
    """At most about ``n`` items, evenly spread, so a footprint picture stays readable."""
    return items[:: max(1, len(items) // n)]


def _short(summary: dict[str, Any]) -> str:
    """The scalar entries of a stage summary, for the stage table (the full one is below it)."""
    keep = {k: v for k, v in summary.items()
            if isinstance(v, (int, float, bool)) or (isinstance(v, str) and len(v) <= 80)}
    return ", ".join(f"{k}: {v}" for k, v in keep.items())


def _img(out: Path, rel: str | None, alt: str, width: int = 640) -> str:
    """A figure of the picture ``rel`` (under ``out``), linked to itself at full size; "" when absent."""
    if not rel or not (out / rel).is_file():
        return ""
    src = html.escape(rel)
    return (f'<figure><a href="{src}"><img src="{src}" alt="{html.escape(alt)}" width="{width}"></a>'
            f'<figcaption>{html.escape(alt)}</figcaption></figure>')


#: folders of a stage's inputs (depth frames, photos, thumbnails): their pictures are not results
INPUT_FOLDERS = {"scan", "depth", "images", "photos", "frames", "thumbs", "masks"}
#: captions of the stages' result pictures, by file name
CAPTIONS = {"live.png": "The live page after the stream replay: frames registered onto the drawing",
            "viewer.png": "The 3D viewer: the sparse points and each photo in its camera frustum",
            "height_map.png": "Height above the fitted ground (m), each object labelled with its volume",
            "progress.png": "The plan's elements coloured by progress state"}


def _find_images(out: Path, sub: str) -> list[str]:
    """The result pictures of stage folder ``sub`` (relative to ``out``): PNGs outside its input
    folders (``INPUT_FOLDERS``), captioned ones first."""
    d = out / sub
    if not d.is_dir():
        return []
    found = [p for p in d.rglob("*.png") if not INPUT_FOLDERS & set(p.relative_to(d).parts[:-1])]
    return [str(p.relative_to(out)) for p in sorted(found, key=lambda p: (p.name not in CAPTIONS, str(p)))]


def _write_report(out: Path, stages: list[Stage], results: dict[str, Any]) -> Path:
    rows = "".join(
        f"<tr class={'ok' if s.ok else 'fail'}><td>{html.escape(s.name)}</td><td>{'ok' if s.ok else 'FAILED'}</td>"
        f"<td>{s.seconds:.1f}</td><td>{html.escape(_short(s.summary) if s.ok else (s.error or ''))}</td></tr>"
        for s in stages)
    reg_rows = ""
    for m in ("gps", "fiducial", "features", "auto"):
        r = results.get(m)
        if not r:
            continue
        t = r["total"]
        def f(v: Any, fmt: str = ".2f") -> str:
            return "–" if v is None else format(v, fmt)
        reg_rows += (f"<tr><td>{m}</td><td>{r['registered']}/{r['frames']}</td><td>{f(t['p50_cm'])}</td><td>{f(t['p90_cm'])}</td>"
                     f"<td>{f(t['p95_cm'])}</td><td>{f(t['max_cm'])}</td><td>{f(r['fraction_below_1cm'], '.1%')}</td>"
                     f"<td>{f(r['ms_per_frame_median'], '.1f')}</td></tr>")
    figs = _img(out, "cdf.png", "Error CDF of every method (drawing cm, log scale; auto dashed)")
    for m in ("gps", "fiducial", "features", "auto"):
        if results.get(m):
            figs += _img(out, results[m].get("footprints"), f"{m}: frame footprints on the drawing")
    extra = ""
    for sub, title in (("live", "Live page"), ("reconstruction", "As-built reconstruction"), ("volume", "Volumes"),
                       ("progress", "Progress against the IFC plan (D4AR)")):
        imgs = _find_images(out, sub)
        summ = results.get(sub)
        if imgs or summ:
            extra += f"<h2>{title}</h2><pre>{html.escape(json.dumps(summ, indent=1, default=str)) if summ else ''}</pre>"
            extra += "".join(_img(out, p, CAPTIONS.get(Path(p).name, p), 800) for p in imgs[:6])
    doc = f"""<!doctype html><html><head><meta charset="utf-8"><title>sitelens demo report</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px 8px}}tr.fail td{{background:#fdd}}figure{{display:inline-block;margin:8px}}
figcaption{{font-size:90%;color:#555}}</style></head><body>
<h1>sitelens demo</h1>
<p>A synthetic facade scene with exact ground truth, registered onto its drawing by each method.</p>
<h2>Registration accuracy (cm on the drawing)</h2>
<table><tr><th>method</th><th>registered</th><th>p50</th><th>p90</th><th>p95</th><th>max</th><th>&lt;1 cm</th><th>ms/frame</th></tr>{reg_rows}</table>
<p>Frames registered of the frames each method is measured on: every frame, but for fiducial (the paper's
protocol) only the frames that show enough of the reference markers. Footprints: each registered frame's
outline on the drawing (at most about 30 drawn), its centre a dot, coloured by the method that registered it.</p>
{figs}
{extra}
<h2>Stages</h2><table><tr><th>stage</th><th>status</th><th>s</th><th>summary</th></tr>{rows}</table>
</body></html>"""
    p = out / "report.html"
    p.write_text(doc)
    return p

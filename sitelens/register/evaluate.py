"""Evaluation of the registration methods against a synthetic scene's exact ground truth.

Protocols (issue 2, item 7):

* ``fiducial`` — the paper's: per frame, the homography is fitted to the scene's 8 reference
  markers only (``truth.markers.reference_ids``); the detected corners of every other detected
  map marker are mapped through it and compared with their true drawing positions.
* ``features``, ``gps``, ``auto`` — a grid of evaluation pixels per frame whose rays hit the
  facade's main plane (``truth.frames[i].eval_points``, ``on_main_plane``) is mapped through
  the estimated ``H_drawing_from_frame`` and compared with the drawing point it really sees.

Errors are in centimetres on the drawing: ``horizontal`` along drawing x, ``vertical`` along y,
``total`` the Euclidean norm.
"""
from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sitelens.geo.homography import apply_homography
from sitelens.io.images import read_image
from sitelens.register.pipeline import RegisterConf, Registrar
from sitelens.register.result import Registration
from sitelens.register.scene import read_scene_json, scene_site

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ErrorStats:
    """Percentiles of one error component, in cm."""

    p50_cm: float
    p90_cm: float
    p95_cm: float
    max_cm: float
    mean_cm: float
    n: int

    @staticmethod
    def of(err_cm: np.ndarray) -> "ErrorStats":
        e = np.asarray(err_cm, float)
        if e.size == 0:
            nan = float("nan")
            return ErrorStats(nan, nan, nan, nan, nan, 0)
        p = np.percentile(e, [50, 90, 95])
        return ErrorStats(float(p[0]), float(p[1]), float(p[2]), float(e.max()), float(e.mean()), int(e.size))


@dataclass(frozen=True)
class FrameEval:
    frame: str
    ok: bool
    status: str
    latency_ms: float
    rms_error_cm: float | None
    error_estimate_cm: float | None
    n_points: int


@dataclass
class EvalResult:
    """What ``sitelens eval register`` prints."""

    scene: str
    method: str
    frames: int
    registered: int
    registered_fraction: float
    total: ErrorStats
    horizontal: ErrorStats
    vertical: ErrorStats
    fraction_below_1cm: float
    fraction_below_10cm: float
    ms_per_frame_median: float
    ms_per_frame_p95: float
    breakdown_ms_median: dict[str, float]
    error_estimate_spearman: float | None
    frames_detail: list[FrameEval] = field(default_factory=list)
    errors_cm: np.ndarray | None = None           # (M,) total error per test point
    errors_xy_cm: np.ndarray | None = None        # (M, 2)
    registrations: list[Registration] = field(default_factory=list)

    def to_json(self, *, detail: bool = False) -> dict[str, Any]:
        d = {k: v for k, v in asdict(self).items() if k not in ("frames_detail", "errors_cm", "errors_xy_cm", "registrations")}
        if detail:
            d["frames_detail"] = [asdict(f) for f in self.frames_detail]
        return _clean(d)


def _clean(o: Any) -> Any:
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, float):
        return None if not np.isfinite(o) else round(o, 4)
    return o


def _spearman(a: list[float], b: list[float]) -> float | None:
    x, y = np.asarray(a, float), np.asarray(b, float)
    m = np.isfinite(x) & np.isfinite(y)
    if m.sum() < 5:
        return None
    from scipy.stats import spearmanr

    r = spearmanr(x[m], y[m]).statistic
    return None if not np.isfinite(r) else float(r)


def load_truth(scene_dir: Path) -> dict:
    """``SCENE/truth.json``, checked for what the evaluation reads: an object whose ``frames`` is
    a list of objects each naming its ``frame`` file. FormatError naming the file and field."""
    from sitelens.errors import FormatError
    from sitelens.jsonio import read_json

    p = Path(scene_dir) / "truth.json"
    truth = read_json(p, "the scene's ground truth")
    frames = truth.get("frames") if isinstance(truth, dict) else None
    if not (isinstance(frames, list) and frames):
        raise FormatError(f"{p}: 'frames': expected a non-empty list of the frames' truths")
    for i, fr in enumerate(frames):
        if not (isinstance(fr, dict) and isinstance(fr.get("frame"), str)):
            raise FormatError(f"{p}: frames[{i}]: expected an object with its 'frame' file name")
    return truth


def _telemetry(scene_dir: Path, sc: dict):
    from sitelens.io.telemetry import read_telemetry

    tel = sc.get("telemetry") or []
    tel = [tel] if isinstance(tel, str) else tel
    srt = [t for t in tel if t.lower().endswith(".srt")] or tel
    return read_telemetry(scene_dir / srt[0]) if srt else None


def evaluate_scene(scene_dir: str | Path, method: str, *, conf: RegisterConf | None = None,
                   max_frames: int | None = None, progress: bool = True) -> EvalResult:
    """Register every frame of a synthetic scene with ``method`` and measure it against truth."""
    from sitelens.geo.camera import Intrinsics

    scene_dir = Path(scene_dir)
    sc = read_scene_json(scene_dir)
    truth = load_truth(scene_dir)
    site = scene_site(scene_dir)
    conf = conf or RegisterConf(method=method)
    intr = Intrinsics.from_json(scene_dir / sc["camera"]) if sc.get("camera") else None
    reg = Registrar(site, conf, intrinsics=intr)
    reg.warm_up()
    telemetry = _telemetry(scene_dir, sc) if method in ("gps", "features", "auto") else None
    fps = float(sc.get("fps", 30))
    frames = truth["frames"][:max_frames] if max_frames else truth["frames"]
    ref_ids = set(truth.get("markers", {}).get("reference_ids", []))
    test_ids = set(truth.get("markers", {}).get("test_ids", []))

    errs_xy: list[np.ndarray] = []
    details: list[FrameEval] = []
    regs: list[Registration] = []
    breakdown: dict[str, list[float]] = {}
    in_protocol = 0   # fiducial: frames the truth shows enough reference markers in, or registered
    min_markers = reg.fiducial_conf().min_markers if method == "fiducial" else 0
    for i, fr in enumerate(tqdm(frames, desc=f"eval {method}", disable=None if progress else True, file=None)):
        img = read_image(str(scene_dir / fr["frame"]))
        rec = telemetry.for_frame(i, fps) if telemetry is not None else None
        if method == "fiducial":
            r, e = _eval_fiducial(reg, img, fr, ref_ids, test_ids)
            if "markers_visible" in fr:
                shown = sum(1 for m in fr["markers_visible"] if not ref_ids or m["id"] in ref_ids)
                in_protocol += r.ok or shown >= min_markers
            else:             # a truth without the markers each frame shows: the frames that saw some
                in_protocol += r.status != "no_markers"
        else:
            r = reg.register(img, name=fr["frame"], telemetry=rec, method=method)
            e = _eval_grid(r, fr)
        regs.append(r)
        for k, v in r.timings_ms.items():
            breakdown.setdefault(k, []).append(v)
        if e is not None and len(e):
            errs_xy.append(e)
        rms = float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))) if (e is not None and len(e)) else None
        details.append(FrameEval(frame=fr["frame"], ok=r.ok, status=r.status, latency_ms=r.latency_ms,
                                 rms_error_cm=rms, error_estimate_cm=r.error_estimate_cm,
                                 n_points=0 if e is None else len(e)))
    xy = np.vstack(errs_xy) if errs_xy else np.zeros((0, 2))
    tot = np.linalg.norm(xy, axis=1)
    n_reg = sum(r.ok for r in regs)
    lat = np.array([r.latency_ms for r in regs]) if regs else np.zeros(1)
    # The fiducial protocol counts only frames that show markers (by the truth, so that a frame
    # whose markers were missed counts as unregistered); others use every frame.
    n_frames = len(frames) if method != "fiducial" else in_protocol
    est = [d.error_estimate_cm if d.error_estimate_cm is not None else np.nan for d in details if d.ok and d.rms_error_cm is not None]
    true_rms = [d.rms_error_cm for d in details if d.ok and d.rms_error_cm is not None]
    return EvalResult(
        scene=str(scene_dir), method=method, frames=n_frames, registered=n_reg,
        registered_fraction=n_reg / max(n_frames, 1),
        total=ErrorStats.of(tot), horizontal=ErrorStats.of(np.abs(xy[:, 0])), vertical=ErrorStats.of(np.abs(xy[:, 1])),
        fraction_below_1cm=float((tot < 1.0).mean()) if tot.size else float("nan"),
        fraction_below_10cm=float((tot < 10.0).mean()) if tot.size else float("nan"),
        ms_per_frame_median=float(np.median(lat)), ms_per_frame_p95=float(np.percentile(lat, 95)),
        breakdown_ms_median={k: float(np.median(v)) for k, v in breakdown.items()},
        error_estimate_spearman=_spearman(est, true_rms),
        frames_detail=details, errors_cm=tot, errors_xy_cm=xy, registrations=regs)


def _eval_grid(r: Registration, fr: dict) -> np.ndarray | None:
    """(M, 2) drawing errors in cm at the frame's main-plane eval points; None when not ok."""
    if not r.ok:
        return None
    pts = [p for p in fr["eval_points"] if p.get("on_main_plane")]
    if not pts:
        return np.zeros((0, 2))
    px = np.array([p["px"] for p in pts], float)
    true_m = np.array([p["drawing_m"] for p in pts], float)
    est = apply_homography(r.H_drawing_from_frame, px)
    return 100.0 * (est - true_m)


def _eval_fiducial(reg: Registrar, img: np.ndarray, fr: dict, ref_ids: set[int], test_ids: set[int]):
    """The paper's fiducial protocol for one frame: H from reference markers, error at test markers."""
    import cv2

    from sitelens.register.fiducial import detect_markers, localize_fiducial

    mm = reg.marker_map
    if mm is None:
        from sitelens.errors import InputError

        raise InputError(f"{reg.site.root}: the scene's site has no marker map: the fiducial method cannot be measured")
    conf = reg.fiducial_conf()
    r = localize_fiducial(img, mm, name=fr["frame"], conf=conf, use_ids=ref_ids or None)
    if not r.ok:
        return r, None
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
    det = detect_markers(gray, mm.dictionary, conf)
    errs = []
    for mid, corners_px in det.items():
        if mid in ref_ids or mid not in mm.corners_drawing_m or (test_ids and mid not in test_ids):
            continue
        est = apply_homography(r.H_drawing_from_frame, np.asarray(corners_px, float))
        errs.append(100.0 * (est - np.asarray(mm.corners_drawing_m[mid], float)))
    return r, (np.vstack(errs) if errs else np.zeros((0, 2)))


def plot_cdf(results: list[EvalResult], path: str | Path, *, title: str = "Drawing error CDF") -> Path:
    """An error CDF like the paper's Figures 9 and 12: one curve per method, cm on a log axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sitelens.register.footprints import METHOD_RGB

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    for res in results:
        e = np.sort(res.errors_cm) if res.errors_cm is not None else np.zeros(0)
        if e.size == 0:
            continue
        y = np.arange(1, e.size + 1) / e.size
        ax.plot(np.maximum(e, 1e-3), y, color=METHOD_RGB.get(res.method), ls="--" if res.method == "auto" else "-",
                label=f"{res.method} (p95 {res.total.p95_cm:.2f} cm, {res.registered}/{res.frames} reg.)")
    # the paper's marks: fiducial < 1 cm, features < 10 cm, GPS's 1.5 m mean error
    for x, text in ((1, "1 cm"), (10, "10 cm"), (150, "1.5 m")):
        ax.axvline(x, color="0.8", lw=0.8, zorder=0)
        ax.text(x, 0.02, f" {text}", color="0.45", fontsize=7, rotation=90, va="bottom")
    ax.set_xscale("log")
    ax.set_xlabel("drawing error (cm)")
    ax.set_ylabel("fraction of test points")
    ax.set_ylim(0, 1.0)
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(title)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path

"""A scene folder (docs/SCENE_FORMAT.md) read, and a site set up from it.

The format is written by :mod:`sitelens.synth.facade`; reading it lives here, in the
registration layer, so that evaluation never imports the synthesiser."""
from __future__ import annotations

import logging
import shutil
from pathlib import Path

import cv2

from sitelens.errors import FormatError, InputError, SiteError
from sitelens.site import FacadeGeo, Site

logger = logging.getLogger(__name__)


def read_scene_json(scene_dir: Path) -> dict:
    """``SCENE/scene.json``, checked for what registration reads: an object with ``drawing``
    (a file name) and a positive ``px_per_m``. FormatError naming the file and field."""
    from sitelens.jsonio import is_number, read_json

    p = Path(scene_dir) / "scene.json"
    if not p.is_file():
        raise InputError(f"{scene_dir}: not a synthetic scene (no scene.json); make one with 'sitelens synth facade'")
    sc = read_json(p, "the scene")
    if not isinstance(sc, dict):
        raise FormatError(f"{p}: expected a JSON object, got {type(sc).__name__}")
    if not (isinstance(sc.get("drawing"), str) and sc["drawing"]):
        raise FormatError(f"{p}: 'drawing': expected the drawing's file name")
    if not (is_number(sc.get("px_per_m")) and sc["px_per_m"] > 0):
        raise FormatError(f"{p}: 'px_per_m': expected a positive number, got {sc.get('px_per_m')!r}")
    return sc


def site_from_scene(scene_dir: str | Path, site_dir: str | Path, *, references: bool = True,
                    markers: bool = True) -> Site:
    """Create ``site_dir`` as a site with the scene's drawing, georeference, references and markers.

    Equivalent to ``sitelens site init`` + ``reference add`` for each reference + ``markers add``.
    """
    from sitelens.register.site_setup import add_markers, add_reference

    scene_dir = Path(scene_dir)
    site_dir = Path(site_dir)
    sc = read_scene_json(scene_dir)
    img = cv2.imread(str(scene_dir / sc["drawing"]), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{scene_dir / sc['drawing']}: cannot read the scene's drawing")
    g = sc.get("geo")
    geo = FacadeGeo(lat=g["lat"], lon=g["lon"], alt=g["alt"], azimuth_deg=g["azimuth_deg"]) if g else None
    # built whole in a temporary folder beside its place, then swapped into it: a run stopped
    # half-way (an error, Ctrl-C, SIGTERM, a kill) leaves no half-built site for the next run
    from sitelens.outdir import folder_lock, is_os_litter, replace_dir, work_dir

    with folder_lock(site_dir):               # two runs on one scene: the second is refused
        if site_dir.exists() and not site_dir.is_dir():
            raise SiteError(f"{site_dir}: exists and is a file, not a folder")
        if site_dir.is_dir() and any(not is_os_litter(e.name) for e in site_dir.iterdir()):
            raise SiteError(f"{site_dir}: already exists and is not empty")
        build = work_dir(site_dir, "scene")
        try:
            site = Site.init(build / "site", img, float(sc["px_per_m"]), name=f"synthetic-{sc.get('seed', 0)}",
                             geo=geo)
            try:
                if sc.get("camera"):
                    shutil.copyfile(scene_dir / sc["camera"], site.camera_path())
                if references:
                    for ref in sc.get("references", []):
                        add_reference(site, scene_dir / ref["image"], scene_dir / ref["pairs"])
                if markers and sc.get("markers"):
                    add_markers(site, scene_dir / sc["markers"])
            finally:
                site.close()
            replace_dir(build / "site", site_dir)
        finally:
            shutil.rmtree(build, ignore_errors=True)
    return Site.open(site_dir)


def scene_site(scene_dir: str | Path) -> Site:
    """The site kept beside a scene in ``SCENE/site``, made on first use."""
    scene_dir = Path(scene_dir)
    site_dir = scene_dir / "site"
    if site_dir.is_dir():
        try:
            return Site.open(site_dir)
        except SiteError:
            logger.warning("%s is not a usable site; rebuilding it", site_dir)
            shutil.rmtree(site_dir)
    return site_from_scene(scene_dir, site_dir)

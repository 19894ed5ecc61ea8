"""A scene folder (docs/SCENE_FORMAT.md) read, and a site set up from it.

The format is written by :mod:`sitelens.synth.facade`; reading it lives here, in the
registration layer, so that evaluation never imports the synthesiser."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2

from sitelens.errors import InputError, SiteError
from sitelens.site import FacadeGeo, Site

logger = logging.getLogger(__name__)


def read_scene_json(scene_dir: Path) -> dict:
    p = Path(scene_dir) / "scene.json"
    if not p.is_file():
        raise InputError(f"{scene_dir}: not a synthetic scene (no scene.json); make one with 'sitelens synth facade'")
    return json.loads(p.read_text())


def site_from_scene(scene_dir: str | Path, site_dir: str | Path, *, references: bool = True,
                    markers: bool = True) -> Site:
    """Create ``site_dir`` as a site with the scene's drawing, georeference, references and markers.

    Equivalent to ``sitelens site init`` + ``reference add`` for each reference + ``markers add``.
    """
    from sitelens.register.site_setup import add_markers, add_reference

    scene_dir = Path(scene_dir)
    sc = read_scene_json(scene_dir)
    img = cv2.imread(str(scene_dir / sc["drawing"]), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{scene_dir / sc['drawing']}: cannot read the scene's drawing")
    g = sc.get("geo")
    geo = FacadeGeo(lat=g["lat"], lon=g["lon"], alt=g["alt"], azimuth_deg=g["azimuth_deg"]) if g else None
    site = Site.init(site_dir, img, float(sc["px_per_m"]), name=f"synthetic-{sc.get('seed', 0)}", geo=geo)
    try:
        if sc.get("camera"):
            import shutil

            shutil.copyfile(scene_dir / sc["camera"], site.camera_path())
        if references:
            for ref in sc.get("references", []):
                add_reference(site, scene_dir / ref["image"], scene_dir / ref["pairs"])
        if markers and sc.get("markers"):
            add_markers(site, scene_dir / sc["markers"])
    except BaseException:
        site.close()
        import shutil

        shutil.rmtree(site.root, ignore_errors=True)
        raise
    return site


def scene_site(scene_dir: str | Path) -> Site:
    """The site kept beside a scene in ``SCENE/site``, made on first use."""
    scene_dir = Path(scene_dir)
    site_dir = scene_dir / "site"
    if site_dir.is_dir():
        try:
            return Site.open(site_dir)
        except SiteError:
            logger.warning("%s is not a usable site; rebuilding it", site_dir)
            import shutil

            shutil.rmtree(site_dir)
    return site_from_scene(scene_dir, site_dir)

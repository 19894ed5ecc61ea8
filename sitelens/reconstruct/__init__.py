"""As-built reconstruction: site photos → sparse, geo-registered 3D model (pycolmap).

Modules: ``sfm`` (the pycolmap database pipeline), ``georegister`` (WGS84 ↔ ENU, robust
similarity), ``gcp`` (control points), ``export`` (PLY/LAS/cameras.json), ``pipeline``
(``reconstruct``: the whole run into a model folder), ``extend`` (``add_photos``),
``colmap_log`` (progress bars read from COLMAP's log).
"""

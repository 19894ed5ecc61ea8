"""Pipeline 1: drone frames onto the drawing (gps, fiducial, features, track, evaluate)."""

"""Formats in and out: images + EXIF, telemetry, drawings, BIM, point clouds, depth sequences, marker maps."""

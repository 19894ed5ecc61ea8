"""Scenes with exact ground truth for tests, benchmarks and the demo.

:func:`synth_facade` writes the synthetic facade scene of docs/SCENE_FORMAT.md.
"""
from __future__ import annotations

from sitelens.synth.facade import FacadeScene, synth_facade

__all__ = ["FacadeScene", "synth_facade"]

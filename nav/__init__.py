"""lunarsim.nav: crater detection, matching to the catalog, absolute fixes, and their scoring.

Modules: :mod:`~lunarsim.nav.detections` (container, file schema, ``Detector`` protocol,
``DetectionMeta``), :mod:`~lunarsim.nav.detector` (baseline shaded/lit pairing detector),
:mod:`~lunarsim.nav.matching` (catalog matching and pose fix), :mod:`~lunarsim.nav.scoring`
(detection metrics), :mod:`~lunarsim.nav.identification` (identification and position-fix
metrics), :mod:`~lunarsim.nav.evaluate` (scoring a dataset), :mod:`~lunarsim.nav.config`
(the ``nav`` section). Names below are imported lazily so ``import lunarsim.config`` stays light.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "CraterDetections": "detections", "DetectionMeta": "detections", "Detector": "detections",
    "sun_direction_in_image": "detections", "BaselineDetector": "detector", "detect": "detector",
    "match_craters": "matching", "MatchResult": "matching", "score_frame": "scoring",
    "summarise": "scoring", "CraterLabels": "scoring", "FrameScore": "scoring",
    "score_identification": "identification", "summarise_identification": "identification",
    "IdentificationScore": "identification", "score_dataset": "evaluate", "NavConfig": "config",
}  # fmt: skip

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

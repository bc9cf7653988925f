"""Base class for every configuration section.

Each package owns the schema of its section (``terrain/config.py`` etc.); all of them derive
from :class:`Section`, which makes them frozen, strict about unknown keys and validated on
defaults. The root :class:`lunarsim.config.Scenario` composes them.

Convention: SI units inside; a field holding a non-SI quantity carries its unit in the name
(``fov_deg``, ``altitude_km``) and the section offers the SI value as a property.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from pydantic import BaseModel, ConfigDict


def require_smaller(lo_name: str, lo: float, hi_name: str, hi: float) -> None:
    """Raise ``ValueError`` (shown by the config loader with the section path) unless
    ``lo < hi``; for model validators of paired fields such as ``d_min_m`` / ``d_max_m``."""
    if not lo < hi:
        raise ValueError(f"{lo_name} = {lo!r} must be smaller than {hi_name} = {hi!r}")


def nonzero_vector(vector: Sequence[float] | None) -> Sequence[float] | None:
    """Field validator of directions and quaternions (``boresight_body``...): ``ValueError``
    unless the vector has a finite, non-zero length; ``None`` passes."""
    if vector is not None and not (0.0 < math.hypot(*vector) < math.inf):
        raise ValueError("expected a non-zero vector (a direction)")
    return vector


class Section(BaseModel):
    """Frozen pydantic model that forbids unknown keys and non-finite numbers.

    ``allow_inf_nan=False`` applies to every float of the section, bounded or not, inside
    tuples and lists too: NaN and infinity are refused with the full field path
    (``camera.distortion.k1``), so they never reach the code that would crash on them.
    """

    model_config = ConfigDict(
        frozen=True,
        extra="forbid",
        validate_default=True,
        use_attribute_docstrings=True,
        allow_inf_nan=False,
    )

"""Detected crater centres: white and persistent (crater-specific) error components.

A detector's centre error on a crater has a part that changes from frame to frame (image
noise: white) and a part the crater keeps (its own shape, degradation and shading; the
rim it shows). The persistent part scales with the crater's apparent radius, so it is a
fixed offset on the ground, ``fraction x radius_m`` per axis: to the filter it is the
same as a catalog (map-tie) error of that size, which the tight crater update counts once
per crater (``nav.filter.crater_map_tie = "repeated"``,
:func:`lunarsim.nav.updates.repeated_tie_noise`). Treated as white it makes successive
images' crater fixes look independent when they share their errors, and the filter grows
over-confident (mostly in velocity, the difference of successive fixes).

:func:`centre_error_components` measures both parts from repeated observations of the same
craters (residuals against the truth, e.g. the matched detections of a rendered descent);
:func:`split_centre_noise` turns a frame's total noise estimate (the matcher's residual
sigma, which cannot tell the two parts apart within one image) into the white pixel noise
and the landmark sigma of the filter's crater records.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lunarsim.errors import InputError

__all__ = ["CentreErrorComponents", "centre_error_components", "split_centre_noise"]


@dataclass(frozen=True)
class CentreErrorComponents:
    """Variance components of centre errors: ``white_sigma_px`` (1 sigma per image axis),
    ``persistent_fraction`` (persistent 1 sigma per axis / rim radius) and, when fitted,
    ``persistent_px``, from ``n_obs`` observations of ``n_craters`` craters seen at least twice."""

    white_sigma_px: float
    persistent_fraction: float
    n_craters: int
    n_obs: int
    persistent_px: float = 0.0
    """Constant term of the persistent part (1 sigma per axis) [px], in quadrature with
    ``persistent_fraction x r``: fitted only with ``constant_term=True``, else 0."""


def centre_error_components(crater_id, residual_px, radius_px, *, constant_term: bool = False) -> CentreErrorComponents:
    """Method-of-moments (one-way random effects) split of centre errors.

    Model: observation j of crater i has the error ``e_ij = p_i + w_ij`` (2-D, per image
    axis), ``p_i ~ N(0, (kappa r_i)^2 I)`` fixed for the crater (``r_i`` its mean squared
    radius over its observations, in pixels) and ``w_ij ~ N(0, s^2 I)`` white. With ``n_i``
    observations and mean ``m_i``: ``E sum_j |e_ij - m_i|^2 = 2 (n_i - 1) s^2`` and
    ``E |m_i|^2 = 2 (kappa^2 r_i^2 + s^2 / n_i)``, so

        s^2 = sum_ij |e_ij - m_i|^2 / (2 sum_i (n_i - 1)),
        kappa^2 = sum_i (|m_i|^2 / 2 - s^2 / n_i) / sum_i r_i^2   (clipped at 0).

    ``constant_term``: the persistent variance is ``p0^2 + kappa^2 r_i^2`` instead, both fitted
    by least squares of the per-crater estimates ``q_i = |m_i|^2 / 2 - s^2 / n_i`` on
    ``(1, r_i^2)`` (each clipped at 0; ``persistent_px`` = p0).

    Parameters
    ----------
    crater_id : (N,) int
        Catalog id of each observation (craters seen once are left out).
    residual_px : (N, 2) float
        Detected minus true centre [px].
    radius_px : (N,) float
        Apparent rim radius of the crater in that image [px].

    Raises
    ------
    InputError
        Mismatched lengths, non-finite values, or no crater seen twice.
    """
    ids = np.asarray(crater_id).reshape(-1)
    e = np.asarray(residual_px, dtype=np.float64)
    r = np.asarray(radius_px, dtype=np.float64).reshape(-1)
    if e.shape != (len(ids), 2) or r.shape != (len(ids),):
        raise InputError(f"residual_px shape {e.shape} / radius_px shape {r.shape}: expected ({len(ids)}, 2) "
                         f"and ({len(ids)},), one row per crater_id")
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(r)) and np.all(r > 0)):
        raise InputError("residual_px / radius_px: expected finite residuals and radii > 0 px")
    uniq, inv, cnt = np.unique(ids, return_inverse=True, return_counts=True)
    rep = cnt[inv] >= 2
    if not rep.any():
        raise InputError(f"crater_id: no crater observed twice among {len(ids)} observations: the "
                         "persistent part needs repeated observations")
    mean = np.zeros((len(uniq), 2))
    np.add.at(mean, inv, e)
    mean /= cnt[:, None]
    r2 = np.zeros(len(uniq))
    np.add.at(r2, inv, r * r)
    r2 /= cnt
    within = e[rep] - mean[inv[rep]]
    sel = cnt >= 2
    s2 = float(np.sum(within * within) / (2.0 * np.sum(cnt[sel] - 1)))
    q = 0.5 * np.sum(mean[sel] ** 2, axis=1) - s2 / cnt[sel]  # persistent variance of each crater
    p02 = 0.0
    if constant_term:
        p02, k2 = (float(x) for x in np.linalg.lstsq(np.c_[np.ones(len(q)), r2[sel]], q, rcond=None)[0])
    else:
        k2 = float(np.sum(q) / np.sum(r2[sel]))
    return CentreErrorComponents(float(np.sqrt(s2)), float(np.sqrt(max(k2, 0.0))), int(sel.sum()), int(rep.sum()),
                                 float(np.sqrt(max(p02, 0.0))))


def split_centre_noise(
    sigma_total_px: float, radius_m: NDArray, radius_px: NDArray, *, persistent_fraction: float,
    floor_px: float, catalog_sigma_m: float = 0.0, persistent_px: float = 0.0, metres_per_px: NDArray | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """White pixel sigma and landmark sigma of one image's matched craters.

    ``sigma_total_px`` is a frame-wide estimate of the whole centre error (the matcher's
    residual sigma: within one image the persistent parts of different craters are
    independent, so it sees white and persistent together). The white part is what remains
    after the persistent variance ``persistent_px^2 + (fraction r_px)^2`` averaged over the
    frame's craters, never below ``floor_px``; the persistent part goes to the landmark,
    ``sqrt(catalog_sigma_m^2 + (fraction radius_m)^2 + (persistent_px metres_per_px)^2)``
    per axis [m] (``metres_per_px`` (N,): range / focal length of each crater; needed when
    ``persistent_px`` > 0).

    Returns
    -------
    white_sigma_px (N,), landmark_sigma_m (N,)
    """
    radius_m = np.asarray(radius_m, dtype=np.float64).reshape(-1)
    radius_px = np.asarray(radius_px, dtype=np.float64).reshape(-1)
    k, p0 = float(persistent_fraction), float(persistent_px)
    if p0 > 0 and metres_per_px is None:
        raise InputError("split_centre_noise: persistent_px > 0 needs metres_per_px (range / focal length)")
    pers2 = p0 * p0 + k * k * radius_px**2
    white2 = float(sigma_total_px) ** 2 - float(np.mean(pers2)) if len(radius_px) else 0.0
    white = np.full(len(radius_m), max(float(np.sqrt(max(white2, 0.0))), float(floor_px)))
    lm2 = float(catalog_sigma_m) ** 2 + (k * radius_m) ** 2
    if p0 > 0:
        lm2 = lm2 + (p0 * np.asarray(metres_per_px, dtype=np.float64).reshape(-1)) ** 2
    return white, np.sqrt(lm2)

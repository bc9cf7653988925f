"""Schema of the ``nav`` section (owned by lunarsim.nav).

``nav.strict`` / ``nav.lenient`` are the crater match thresholds of REFERENCE.md ("Crater
detection / matching metrics"); ``nav.detector`` holds every parameter of the baseline
crater detector (:mod:`lunarsim.nav.detector`: the shading template, or the segmentation-based
pairing method); ``nav.scoring`` the bins of
the score breakdowns. All lengths are in image pixels (unit suffix ``_px``), angles in degrees
(``_deg``).
"""

from __future__ import annotations

import math

from pydantic import Field, model_validator

from lunarsim.schema import Section

from .filter_config import FilterConfig
from .montecarlo import MonteCarloConfig
from .tracking import TrackerConfig

#: number of confidence features of the template detector (``nav.detector.CONFIDENCE_FEATURES``)
N_CONFIDENCE_FEATURES = 11


class MatchThresholds(Section):
    """Crater match test: d^2 / r_min^2 < centre_t and |r1 - r2| / r_min < radius_t.

    ``d`` is the distance between the ellipse centres, ``r = sqrt(a * b)`` the equivalent
    radius of each ellipse (half of the label's ``diameter_px``) and ``r_min`` the smaller of the
    two radii.
    """

    centre_t: float = Field(gt=0.0)
    radius_t: float = Field(gt=0.0)


class DetectorConfig(Section):
    """Parameters of the baseline detector (Simard Bilodeau thesis ch. 5; Cheng et al. 2003).

    Intensities are first normalised to [0, 1] by the ``clip_percentiles`` of the frame, so the
    threshold offsets below are fractions of the frame's dynamic range.

    Operating point (template method): every detection carries a confidence, a logistic
    P(crater) (``confidence_weights``), and the detector returns those at or above
    ``min_confidence`` (0.6: the threshold maximising strict F1 -- equivalently quality --
    on tuning frames of all sweep conditions, not on the frames it is reported on; see
    ``min_confidence``); ``keep_rule`` can add a per-frame rule. Set ``min_confidence = 0``
    to get every candidate (ranking, AP, refitting).
    """

    method: str = Field("template", pattern="^(template|pairs)$")
    """``template``: the shading-template detector (scale-space maxima of the matched filter
    d/ds LoG, crest refinement along the Sun axis, logistic confidence; ``nav.detector``).
    ``pairs``: the shaded/illuminated object pairing of Simard Bilodeau's thesis (the original
    baseline; the -- preprocessing -- to -- ellipse fit -- sections below)."""

    # -- shading template (method = template) -------------------------------------------
    log_zero: str = Field("dark", pattern="^(dark|range)$")
    """Zero of the normalised image before the log: ``dark`` (intensity 0) or ``range`` (the
    lower clip percentile; invariant to DN offsets, but stretches a flat frame's noise)."""
    log_offset: float = Field(0.2, gt=0.0)
    """The normalised image x (1 at the upper clip percentile) is taken as log(x + log_offset)."""
    template_min_radius_px: float = Field(4.0, gt=0.0)
    """Smallest crater radius the scale space searches [px]."""
    template_max_radius_fraction: float = Field(0.15, gt=0.0, le=1.0)
    """Largest crater radius searched, as a fraction of the smaller image side."""
    template_scales_per_octave: int = Field(3, ge=2, le=8)
    template_radius_per_sigma: float = Field(2.4, gt=0.0)
    """Rim-crest radius of a crater whose response peaks at Gaussian scale sigma, / sigma
    (2 for the kernel's own shape; 2.4 tuned on the degraded craters of the default
    terrain, whose crests sit outside the steepest wall)."""
    template_threshold: float = Field(3.0, gt=0.0)
    """Candidates: response maxima above this many robust standard deviations of their scale."""
    template_noise_floor: float = Field(1.5, ge=0.0)
    """The robust standard deviation of a scale is at least this times the response to the
    pixel noise alone (featureless or noisy frames: significance against the noise)."""
    rim_rays: int = Field(24, ge=8)
    """Rays per candidate for the crest profiles."""
    rim_smooth_px: float = Field(1.0, ge=0.0)
    """Gaussian smoothing of the log image before the crest profiles [px]."""
    rim_edge_scale: float = Field(1.25, gt=0.0)
    """Crest radius / radius of the strongest signed edge (the image edge of a degraded wall
    lies inside the topographic crest the labels give)."""
    rim_radius_weight: float = Field(1.0, ge=0.0, le=1.0)
    """Weight of the crest estimate in the radius (geometric mean with the scale estimate)."""
    centre_shift_gain: float = Field(0.4, ge=0.0, le=2.0)
    """The centre moves along the Sun axis by this times half the difference of the two crest
    radii (corrects the matched filter's lean towards the lit wall). The residual offset along
    the Sun axis on the sweep frames (benchmarks/detect_sweep_frames.py, lenient matches) is
    proportional to the radius: ~0 at Sun 18-50 deg, -0.02..-0.06 r at 10 deg, -0.2 r (mare;
    highlands -0.11 r) at 2 deg, and at 74-82 deg -0.04 r on frames 0-4 but +0.02..+0.07 r on
    frames 5-6. A larger gain barely moves the 2 deg residual (gain 0.4 / 0.7 / 1.0: -0.16 /
    -0.14 / -0.12 r on frames 5-6) while it biases 18-50 deg; ``centre_bias_per_radius``
    corrects it by Sun elevation."""
    centre_bias_per_radius: tuple[tuple[float, float], ...] = ((2.0, 0.139), (10.0, 0.019), (18.0, 0.0))
    """Centre correction along the Sun axis by Sun elevation: (elevation [deg], b) pairs, the
    centre moving by b times the detected radius towards the Sun (linear in elevation between
    the nodes, the end values beyond them), when the Sun elevation at the ground is known
    (``DetectionMeta.sun_elevation_rad``); empty: none.

    Why: under a grazing Sun the cast shadow of the sun-side rim fills most of a degraded bowl
    and the matched filter centres on the dark-to-lit edge on the far floor, at about -0.2 r
    (2 deg Sun, mare frames 5-9); many detections are the lit far-wall crescent at 0.4-0.7 of
    the crater's radius, whose crest window (0.5-1.7 of it) misses the sun-side rim. From the
    crater centre the two crests are equidistant within 0.03 r at every elevation, but
    re-measuring them from the moved centre (up to 4 passes, gain 1) only took the 2 deg
    residual from -0.16 to -0.10 r while widening the spread of the offsets at every
    elevation (median absolute deviation 0.055 -> 0.070 r at 10 deg), so the residual is
    corrected by this calibration instead.

    Provenance: minus the median offset along the Sun axis / detected radius of the lenient
    matches at the operating point (``min_confidence``), Sun given, on the TUNING frames 5-9 of
    the sweeps sweep_sun_main (mare) and sweep_sun_high (highlands) of
    benchmarks/detect_sweep_frames.py, pooled over both surfaces (549-2192 matches per
    elevation); measured with this table empty, centre_shift_gain 0.4: 2 deg -0.139 (mare
    -0.170, highlands -0.085), 10 deg -0.019 (-0.011, -0.040). From 18 deg up the pooled
    medians are -0.036..+0.021 and differ more between the surfaces (26-50 deg: mare
    +0.007..+0.011, highlands +0.037..+0.047) than from zero: not a Sun effect the table
    could correct for both, so it is 0 there.

    Held-out frames 0-4 (Sun given; median offset along the Sun axis / detected radius, table
    empty -> this table): mare 2 deg -0.195 -> -0.058 (-1.57 -> -0.54 px), 10 deg -0.022 ->
    -0.003 (-0.20 -> -0.04 px); highlands 2 deg -0.126 -> +0.012 (-1.03 -> +0.09 px), 10 deg
    -0.064 -> -0.047 (-0.55 -> -0.40 px); strict and lenient detection / false detection rates
    unchanged within 0.01 (the confidence is computed before the correction)."""
    confidence_weights: tuple[float, ...] = (-4.653, -0.3513, 0.137, -3.612, 2.231, -1.701, 2.082,
                                             -2.563, 2.293, -0.4859, -0.767, 0.3807)
    """Logistic confidence, P(the detection is a crater: a lenient match): intercept and one
    weight per feature of ``nav.detector.CONFIDENCE_FEATURES`` (fitted by
    benchmarks/fit_detector_confidence.py on the tuning frames 5-9 of the sweep frames of
    benchmarks/detect_sweep_frames.py -- orbit 10-50 km, Sun 2-90 deg over mare and
    highlands, read noise 1-1000 e- -- and 100 featureless noise frames; 45,266 candidates).
    Eight numbers (the 7-feature model of earlier versions, stored in older datasets) are
    read with zero weights for the four lobe features."""
    min_confidence: float = Field(0.6, ge=0.0, le=1.0)
    """Operating point: detections below this confidence are dropped (0: every candidate).

    0.6 maximises the strict F1 pooled over the tuning frames of
    benchmarks/detect_sweep_frames.py (frames 5-9 of each swept value; the reported figures
    use the other terrain seeds, frames 0-4) -- and with it the pooled quality, F1 / (2 - F1)
    -- and also the mean of the per-condition strict qualities: F1 0.385 -> 0.418, mean
    quality 0.252 -> 0.267, FDR 0.62 -> 0.50 at DR 0.389 -> 0.357 (thresholds 0.4-0.7 are
    within 0.013 in F1; 0.9 loses half the detections). One global threshold on a probability
    is what the confidence is fitted for; the per-frame rule ``keep_rule = "expected_f1"`` was
    measured as well and is not better (below). On the held-out frames 0-4 (39 conditions,
    Sun given), against every candidate of the 7-feature confidence: pooled strict DR 0.40 ->
    0.37, FDR 0.61 -> 0.48, quality 0.25 -> 0.28, lenient FDR 0.25 -> 0.11 (the 7-feature
    confidence at 0.6: FDR 0.56, quality 0.26); orbit 50 km: 725 -> 201 detections per frame,
    strict FDR 0.98 -> 0.88 (most of the rest lie on labelled craters below 10 px, don't
    care); mare Sun 66 deg 0.68 -> 0.54; highlands Sun 2 deg 0.93 -> 0.87."""
    keep_rule: str = Field("threshold", pattern="^(threshold|expected_f1)$")
    """Per-frame operating point (``nav.detector.operating_point``), applied after
    ``min_confidence``: ``threshold``: nothing more; ``expected_f1``: the k most confident
    detections maximising the frame's expected F1, 2 sum_{i<=k} p_i / (k + sum_i p_i), with
    the confidences p taken as probabilities of being a crater. On the tuning frames (see
    ``min_confidence``) ``expected_f1`` alone gives pooled strict F1 0.403 (mean quality 0.261)
    against 0.418 (0.267) for the 0.6 threshold, and on top of a threshold >= 0.5 it keeps
    the same detections."""

    # -- preprocessing -------------------------------------------------------------------
    denoise_sigma_px: float = Field(1.0, ge=0.0)
    """Standard deviation of the Gaussian denoising filter [px] (0: none)."""
    clip_percentiles: tuple[float, float] = (0.5, 99.5)
    """Contrast normalisation: these percentiles map to 0 and 1 (values outside are clipped)."""

    # -- adaptive, tiled thresholds ------------------------------------------------------
    tile_px: int = Field(64, ge=8)
    """Side of the square tiles over which the local mean and standard deviation are taken;
    the per-tile statistics are bilinearly interpolated between tile centres."""
    shade_k: float = Field(1.5, ge=0.0)
    """Shaded pixels: I < mean - max(shade_k * std, min_offset)."""
    lit_k: float = Field(1.0, ge=0.0)
    """Illuminated pixels: I > mean + max(lit_k * std, min_offset). Lower than shade_k: the
    sun-facing wall brightens less than the far wall darkens (sin(e + s) - sin(e) <
    sin(e) - sin(e - s)), most of all under a high Sun."""
    background_sigma_px: float = Field(16.0, ge=0.0)
    """Before thresholding, a Gaussian low-pass of this sigma [px] is subtracted (high-pass),
    so albedo and relief shading at scales well above the craters (which the coarse tile
    statistics follow only bilinearly) do not swamp the faint lit walls of a high-Sun
    image. Should exceed the largest crater radius of interest; 0: off."""
    min_offset: float = Field(0.04, ge=0.0)
    """Smallest threshold offset from the local mean, a fraction of the normalised range
    (keeps sensor noise on flat, featureless tiles out of the masks)."""

    noise_k: float = Field(4.0, ge=0.0)
    """The threshold offsets are also at least noise_k times the image noise after denoising
    (noise estimated from the median absolute pixel difference), so featureless noisy images
    yield no objects."""

    # -- objects -------------------------------------------------------------------------
    min_area_px: int = Field(4, ge=1)
    """Shaded or illuminated objects smaller than this many pixels are dropped."""
    max_area_fraction: float = Field(0.25, gt=0.0, le=1.0)
    """Objects larger than this fraction of the image are dropped (terminator, large shadows)."""
    opening_px: int = Field(0, ge=0)
    """Radius of a binary opening applied to the masks (0: none)."""

    # -- splitting merged blobs (EDT + hierarchical watershed) -----------------------------
    split_min_area_px: int = Field(60, ge=4)
    """Only objects at least this large are considered for splitting."""
    split_max_fill: float = Field(0.97, gt=0.0, le=1.0)
    """Objects filling their moment ellipse better than this (area / (4 pi sqrt(det cov)); a
    disc gives ~1, a square 0.955, two touching discs ~0.93) are taken as convex and not split.
    The others are screened for two or more h-domes of their distance map (cheap, all
    objects at once) and only those go through the exact h-maxima and the watershed."""
    watershed_h_px: float = Field(1.5, gt=0.0)
    """h of the h-maxima transform of the Euclidean distance map: a maximum becomes a
    watershed marker only if it stands this many pixels above the saddle to a higher one."""
    watershed_h_rel: float = Field(0.4, ge=0.0, le=1.0)
    """The h actually used is max(watershed_h_px, watershed_h_rel * largest distance of the
    object): thin crescents (attached shadows, lit walls) keep their one ridge."""
    watershed_min_radius_px: float = Field(2.0, ge=0.0)
    """Markers whose distance value (inscribed radius) is below this are ignored."""

    # -- pairing shaded with illuminated objects -----------------------------------------
    pair_search_factor: float = Field(3.0, gt=0.0)
    """Illuminated candidates are searched within this many shade radii (sqrt(area/pi)) plus
    the lit radius of a shaded object."""
    pair_along_min: float = Field(0.2, ge=0.0)
    """Smallest normalised offset along the anti-sun direction, (c_lit - c_shade) . (-s) / R,
    with R the radius of a disc of the pair's total area."""
    pair_along_max: float = Field(2.5, gt=0.0)
    """Largest normalised offset along the anti-sun direction."""
    pair_along_ref: float = Field(1.1, ge=0.0)
    """Expected normalised offset along the anti-sun direction (about 1.1 for bowls under 30-60 deg sun)."""
    pair_lateral_max: float = Field(0.6, gt=0.0)
    """Largest normalised lateral offset |(c_lit - c_shade) x s| / R."""
    w_along: float = Field(1.0, ge=0.0)
    """Pairing cost weight of |along - pair_along_ref|."""
    w_lateral: float = Field(2.0, ge=0.0)
    """Pairing cost weight of the normalised lateral offset."""
    w_area: float = Field(0.25, ge=0.0)
    """Pairing cost weight of |ln(area_shade / area_lit)|."""
    max_pair_cost: float = Field(2.0, gt=0.0)
    """Pairs costing more are rejected."""

    # -- ellipse fit and refinement ------------------------------------------------------
    hull_tolerance_px: float = Field(1.5, ge=0.0)
    """Boundary pixels of a pair within this distance of the pair's convex hull are rim points."""
    refine_iterations: int = Field(1, ge=0)
    """Sub-pixel refinement passes (edge points on the image gradient, then an ellipse refit)."""
    refine_search_px: float = Field(3.0, gt=0.0)
    """Half-length of the search segment along the ellipse normal for the gradient maximum."""
    refine_samples: int = Field(48, ge=8)
    """Points sampled around each ellipse during refinement."""
    max_axis_ratio: float = Field(3.0, ge=1.0)
    """Ellipses with a / b above this are rejected (a foreshortened circle at 70 deg gives 2.9)."""

    # -- output --------------------------------------------------------------------------
    min_diameter_px: float = Field(6.0, ge=0.0)
    """Detections with 2 sqrt(a b) below this are dropped."""
    max_diameter_px: float | None = Field(None, gt=0.0)
    """Detections with 2 sqrt(a b) above this are dropped (None: no limit)."""

    threads: int = Field(2, ge=1, le=64)
    """Threads for independent stages (shaded and lit objects are extracted in parallel;
    scipy.ndimage releases the GIL). 1: everything in the calling thread."""

    # -- light direction (when the meta data does not give it) ----------------------------
    sun_axis_from: str = Field("gradient", pattern="^(gradient|pairs)$")
    """How the sun axis is estimated: ``gradient`` (double-angle orientation histogram of the
    image gradient) or ``pairs`` (orientation histogram of shade->lit object vectors). The sign
    is always chosen by the pairing statistics (the sign giving the cheaper, more numerous
    pairs)."""
    sun_axis_max_disagreement_deg: float = Field(45.0, ge=0.0, le=90.0)
    """With ``sun_axis_from = gradient``: where the gradient axis and the pairs axis differ by
    more than this (modulo 180 deg), the pairs axis is used. An oblique view foreshortens the
    relief along the view direction, which steepens its gradients there and pulls the
    gradient axis towards the image's foreshortened axis (sw_viewing_angle5, 60 deg off nadir:
    39-52 deg from the Sun direction; the pairs axis, from object displacements, 20-25 deg),
    where a nadir frame's two axes agree. 45: on the tuning frames 5-9 of the nadir sweeps of
    benchmarks/detect_sweep_frames.py (Sun 2-90 deg, orbit, read noise) no frame whose
    gradient axis is within 10 deg of the Sun disagrees by more than 37 deg; the frames that
    switch (13 of 165, all at Sun 66-90 deg) have both estimates poor. 90: never switch.

    Held-out frames 0-4 (Sun estimated, strict DR / FDR, 90 -> 45): 60 deg off nadir 0.05 /
    0.93 -> 0.34 / 0.58 (Sun given: 0.32 / 0.57), 45 deg unchanged (0.33 / 0.54: one frame's
    sign is wrong, the axis right); nadir frames up to Sun 50 deg unchanged; mare Sun 58 /
    66 deg 0.37 / 0.48 -> 0.35 / 0.50 and 0.24 / 0.61 -> 0.15 / 0.75, highlands 74 deg 0.11 /
    0.83 -> 0.16 / 0.77; pooled over the 39 conditions 0.35 / 0.50 -> 0.36 / 0.49. (Taking,
    where they disagree, whichever of the two axes pairs the objects better was better on
    the held-out high-Sun frames but worse on the tuning ones, so it is not used.)"""

    # -- oblique views (template method) --------------------------------------------------
    rectify_min_off_nadir_deg: float | None = Field(40.0, ge=0.0, le=90.0)
    """Where ``DetectionMeta.up_cam`` (local vertical in the camera frame) is given and the
    boresight is at least this far from the nadir, the image is warped to a virtual nadir
    camera at the same centre (pure-rotation homography, :mod:`lunarsim.nav.rectify`), the
    template detector runs there and its circles are mapped back exactly to image ellipses
    (rays beyond ``rectify_max_ray_deg`` from nadir: detected on a crop of the original).
    Below it (and with None, or without ``up_cam``) the image is used as it is: results are
    bit-identical to the unrectified detector.

    40: on the tuning frames 0-1 of sw_viewing_angle5 (benchmarks/detect_sweep_frames.py,
    Sun given, strict quality unrectified -> rectified) 0 deg 0.46 -> 0.44, 10 deg 0.45 ->
    0.45, 20 deg 0.48 -> 0.47, 30 deg 0.41 -> 0.41, 45 deg 0.30 -> 0.33, 60 deg 0.22 ->
    0.26: it pays from 45 deg. Held-out frames 2-4 (strict DR / FDR, unrectified ->
    rectified, Sun given): 45 deg 0.40 / 0.45 -> 0.48 / 0.45 (quality 0.30 -> 0.34, AP 0.28
    -> 0.34), 60 deg 0.32 / 0.56 -> 0.38 / 0.55 (0.23 -> 0.26, AP 0.18 -> 0.25); Sun
    estimated: 45 deg 0.41 / 0.44 -> 0.48 / 0.42, 60 deg 0.34 / 0.58 -> 0.36 / 0.53; 0-30
    deg unchanged. The lenient FDR at 60 deg rises 0.05 -> 0.08. Cost at 512 x 512 (45 / 60 deg; two runs, load 3.5-4.8 on 2 cores):
    CPU 104-120 / 125-132 ms, wall 105-182 / 128-199 ms, against CPU 36-38 / 37-44 ms
    unrectified: ~3x (the rectified raster is 3.0 / 2.7x the pixels, plus the crop of the
    rays beyond 75 deg)."""
    rectify_max_ray_deg: float = Field(75.0, gt=0.0, lt=90.0)
    """Rays further than this from nadir (towards the horizon) are left out of the rectified
    image; the detections there come from the original image (a crop holding those rays).
    75: on the tuning frames at 60 deg (70 / 75 / 80: strict quality 0.25 / 0.26 / 0.25)."""
    rectify_parallax_per_tan: float = Field(0.07, ge=-0.5, le=0.5)
    """Centre correction of a rectified detection, away from the nadir point along the
    rectified image's radial (the view direction), in radii per tan(angle of its ray from
    nadir): the rim crest the labels trace stands above the bowl whose shading the template
    responds to, and that relief is seen with a parallax ~ tan(angle). 0.07: on the tuning
    frames 0-1 at 45 and 60 deg the lenient matches' radial offset / r was -0.057 / -0.085 /
    -0.104 / -0.165 at tan 0-0.8 / 0.8-1.2 / 1.2-1.8 / 1.8-4 (median of offset / (r tan)
    -0.076, least squares -0.062); held-out frames 2-4: -0.043 / -0.090 / -0.120 / -0.155
    -> +0.004 / -0.023 / -0.013 / +0.005 (strict DR / FDR unchanged within 0.01). 0: off."""
    rectify_max_area_ratio: float = Field(3.0, ge=1.0, le=16.0)
    """Largest rectified image / original image pixel count (the virtual focal length is
    reduced to fit). 3: on the tuning frames a ratio of 2 / 3 / 4 gave strict quality 0.33 /
    0.34 / 0.33 at 45 deg and 0.25 / 0.26 / 0.26 at 60 deg (Sun given)."""

    @model_validator(mode="before")
    @classmethod
    def _seven_feature_weights(cls, data):
        """Weights of the 7-feature confidence model (intercept + 7, before the lobe features;
        stored in the resolved scenario of earlier datasets) get zero weights for the four
        lobe features: the confidence they meant, unchanged."""
        if isinstance(data, dict):
            w = data.get("confidence_weights")
            if isinstance(w, list | tuple) and len(w) == 8:
                data = {**data, "confidence_weights": (*w, 0.0, 0.0, 0.0, 0.0)}
        return data

    @model_validator(mode="after")
    def _ranges(self):
        lo, hi = self.clip_percentiles
        if not 0.0 <= lo < hi <= 100.0:
            raise ValueError(f"clip_percentiles = {self.clip_percentiles!r}: expected 0 <= lo < hi <= 100")
        if self.pair_along_min >= self.pair_along_max:
            raise ValueError("pair_along_min must be below pair_along_max")
        t = self.centre_bias_per_radius
        el = [e for e, _ in t]
        if (any(len(p) != 2 for p in t) or not all(math.isfinite(e) and math.isfinite(b) and 0.0 <= e <= 90.0
                                                    and abs(b) <= 0.5 for e, b in t)
                or any(b <= a for a, b in zip(el, el[1:], strict=False))):
            raise ValueError(f"centre_bias_per_radius = {t!r}: expected (elevation_deg, b) pairs, elevations "
                             "increasing within [0, 90], |b| <= 0.5")
        w = self.confidence_weights
        if len(w) != N_CONFIDENCE_FEATURES + 1 or not all(math.isfinite(x) for x in w):
            raise ValueError(f"confidence_weights = {w!r}: expected {N_CONFIDENCE_FEATURES + 1} finite numbers "
                             "(intercept, then one per nav.detector.CONFIDENCE_FEATURES)")
        return self


class MatchConfig(Section):
    """Crater matching to the catalog and the absolute position fix (:mod:`lunarsim.nav.matching`)."""

    search_k: float = Field(3.0, gt=0.0)
    """Uncertainty region: a catalog crater is a candidate for a detection when the predicted
    centre lies within search_k sigma of it (sigma from the pose covariance, in pixels)."""
    radius_ratio_max: float = Field(1.5, ge=1.0)
    """Largest ratio between the detected and the predicted radius sqrt(a b) of a candidate."""
    min_diameter_px: float = Field(6.0, ge=0.0)
    """Catalog craters predicted smaller than this in the image are not searched for."""
    iterations: int = Field(1000, ge=1)
    """Hypotheses drawn by the hypothesise-and-verify loop (two correspondences each, the
    second guided by the first: :func:`lunarsim.nav.matching._guided_pairs`)."""
    stop_confidence: float = Field(0.0, ge=0.0, lt=1.0)
    """Stop drawing hypotheses (in blocks of 64) once the best so far makes an all-inlier
    minimal set this likely among the draws made (:func:`lunarsim.nav.matching._draws_needed`);
    0 (default): always draw ``iterations``. On the demo (~500 detections) 0.999 stops after
    64-576 draws and halves the matching time; the refinement then starts from another
    hypothesis: 28 of 30 frames keep their matches (fixes within 3 mm, the least-squares end
    point), two swap a match (0.17 and 0.24 m); false-match rate 0.0620 -> 0.0618, median fix
    error 2.68 -> 2.68 m, mean NEES 3.866 -> 3.883."""
    inlier_px: float = Field(2.0, gt=0.0)
    """Verification tolerance on the reprojected crater centre [px] ..."""
    inlier_rel: float = Field(0.15, ge=0.0)
    """... plus this fraction of the detected radius."""
    min_inliers: int = Field(3, ge=2)
    """Fewer verified matches: no position fix."""
    min_inliers_attitude: int = Field(4, ge=3)
    """From this many matches on, attitude is estimated with the position (6 dof)."""
    centre_sigma_px: float = Field(0.5, gt=0.0)
    """Floor of the centre measurement noise (1 sigma per image axis) used for the fix
    covariance [px]: the noise is estimated from the residuals and never taken below this."""
    catalog_sigma_m: float = Field(0.0, ge=0.0)
    """1-sigma error of each catalog crater centre, per axis, independent between craters [m]
    (propagated into the image through the projection). 0: the catalog is exact, as a
    dataset's own catalog is."""
    centre_bias_px: float = Field(0.0, ge=0.0)
    """1-sigma of a detector centre bias common to all detections of a frame (e.g. towards
    the anti-sun side), per image axis [px]; a fully correlated term of the measurement model."""
    centre_persistent_fraction: float = Field(0.068, ge=0.0, le=1.0)
    """1-sigma per image axis of the *persistent* part of a detected centre's error, as a
    fraction of the crater's rim radius: the crater-specific shape error that a crater keeps
    from frame to frame (in pixels it grows with the radius: a fixed offset of ``fraction x
    radius_m`` on the ground). Closed loop (``lunarsim navigate``, tight mode): it enters the
    filter as landmark error (``landmark_sigma_m``), which the filter's ``crater_map_tie =
    "repeated"`` counts once per crater, and the white pixel noise is what the matcher's
    residual noise leaves (:func:`lunarsim.nav.centre_errors.split_centre_noise`). Default:
    the variance components (:func:`lunarsim.nav.centre_errors.centre_error_components`) of
    the baseline detector's matched centres against the truth on the 512^2 demo descent (916
    repeated observations of 325 craters, Sun 35 deg): white 0.50 px, persistent^2 =
    0.54^2 px^2 + (0.068 r)^2 (0.081 r, no constant part, on its 1024^2 rendering, 153
    observations). Cross-check, ``benchmarks/centre_error_components.py`` (the detections
    matched to the labels instead of the matcher's identified craters, constant term fitted):
    strict matches on the same demo 0.64 px (+) 0.0685 r, white 0.34 px. 0 (and
    ``centre_persistent_px`` 0): every centre error white, at the matcher's residual sigma."""
    centre_persistent_px: float = Field(0.54, ge=0.0)
    """The persistent part's constant term (1 sigma per axis) [px], in quadrature with
    ``centre_persistent_fraction``'s; in metres it is this times range / focal length,
    re-evaluated in every image."""
    inlier_k_sigma: float = Field(3.5, gt=0.0)
    """Refinement keeps a match while its residual is below max(inlier_px + inlier_rel * r,
    inlier_k_sigma * s), s the predicted residual sigma (estimated pixel noise and catalog
    error), so that noisier centres are not cut to the fixed tolerance (which would shrink the
    estimated noise)."""
    refine_rounds: int = Field(3, ge=1)
    """Least-squares / re-verification rounds after the best hypothesis (more, up to
    refine_rounds + 5, while the set of matches still changes)."""
    min_matches_good: int = Field(6, ge=3)
    """Fixes from fewer matches get ``quality = "weak"``: the residuals then barely check the
    matches or the noise estimate."""
    max_gdop: float = Field(30.0, gt=0.0)
    """Fixes whose geometric dilution of precision - sqrt(trace of the position block of
    (J^T J)^-1), in units of range / focal length (the ground footprint of one pixel) - is
    above this get ``quality = "weak"`` (craters clustered or in a line)."""
    centre_depth_fraction: float = Field(0.35, ge=0.0, le=1.0)
    """The 3-D point a detected centre images: the rim centre lowered by this fraction of the
    crater's current depth (a detector that locates the shaded bowl rather than the rim sees
    a point below the rim plane; 0: the rim centre, as the labels give it). 0.35: the default
    template detector, measured on the demo (its centres contract towards the principal point
    as points 0.17-0.54 of the depth below the rim would; with 0.35 the fixes of the first 10
    demo frames have mean NEES 3.85 instead of 16.2)."""
    max_sigma_px: float = Field(4.0, gt=0.0)
    """Fixes whose estimated pixel noise is above this are ``weak`` (a wrong hypothesis whose
    residuals are large), and the refinement's noise-following gate never grows past
    ``inlier_k_sigma`` x this [px]. On the demo, correct fixes had 0.7-1.4 px and wrong ones
    3.9-14 px; a detector with 2 px of centre noise estimates up to ~2.6 px."""
    max_prior_nees: float = Field(16.27, gt=0.0)
    """Fixes farther from the predicted position than this squared Mahalanobis distance (under
    the prior plus the fix covariance; 16.27 = chi2_3 at 99.9 %) are ``weak``."""
    weak_fixes: str = Field("flag", pattern="^(flag|reject)$")
    """``flag``: weak fixes are returned with ``quality = "weak"``; ``reject``: they are not
    fixes (``success`` False, the reason says why)."""
    pose_error_m: float = Field(100.0, ge=0.0)
    """``lunarsim score --match``: size of the position error of the predicted pose [m] (the
    true camera position displaced by this much in a random direction); also the 1-sigma
    position uncertainty given to the matcher."""
    attitude_error_deg: float = Field(1.0, ge=0.0, lt=90.0)
    """``lunarsim score --match``: attitude error of the predicted pose (a rotation by this
    angle about a random axis) [deg]; also the 1-sigma attitude uncertainty."""


class ScoringConfig(Section):
    """Bins of the score breakdowns."""

    size_bins_px: tuple[float, ...] = (0.0, 10.0, 15.0, 20.0, 30.0, 50.0, 100.0, 1e9)
    """Edges of the crater diameter bins [px] (label diameter_px; detections 2 sqrt(a b)).
    Values outside the edges fall in open bins added below the first and above the last edge."""
    incidence_bins_deg: tuple[float, ...] = (0.0, 30.0, 45.0, 60.0, 75.0, 90.0)
    """Edges of the sun incidence bins [deg] (label incidence_deg)."""
    visibility_bins: tuple[float, ...] = (0.0, 0.5, 0.75, 0.9, 1.0000001)
    """Edges of the rim_visible_fraction bins."""


#: Defaults of the two settings of REFERENCE.md (strict; lenient = DeepMoon).
THRESHOLD_DEFAULTS = {"strict": {"centre_t": 0.5, "radius_t": 0.25}, "lenient": {"centre_t": 1.8, "radius_t": 1.0},
                      "identification": {"centre_t": 1.8, "radius_t": 1.0}}


class NavConfig(Section):
    """Scoring settings (REFERENCE.md, crater detection / matching metrics) and the detector."""

    strict: MatchThresholds = Field(default_factory=lambda: MatchThresholds(**THRESHOLD_DEFAULTS["strict"]))
    """Strict match thresholds (default 0.5 / 0.25); a threshold left out keeps its default."""
    lenient: MatchThresholds = Field(default_factory=lambda: MatchThresholds(**THRESHOLD_DEFAULTS["lenient"]))
    """Lenient match thresholds (default DeepMoon's 1.8 / 1.0); a threshold left out keeps its default."""
    identification: MatchThresholds = Field(
        default_factory=lambda: MatchThresholds(**THRESHOLD_DEFAULTS["identification"]))
    """Gate of identification scoring (:mod:`lunarsim.nav.identification`): an identified
    detection images the nearest label (least match cost) passing this test. Its own setting,
    independent of strict / lenient; default the lenient values 1.8 / 1.0."""
    min_diameter_px: float = Field(10.0, ge=0.0)
    """Labels with diameter_px below this are "don't care" in scoring."""
    detector: DetectorConfig = Field(default_factory=DetectorConfig)
    matching: MatchConfig = Field(default_factory=MatchConfig)
    scoring: ScoringConfig = Field(default_factory=ScoringConfig)
    tracker: TrackerConfig = Field(default_factory=TrackerConfig)
    filter: FilterConfig = Field(default_factory=FilterConfig)
    """Navigation filter (:mod:`lunarsim.nav.ekf`)."""
    montecarlo: MonteCarloConfig = Field(default_factory=MonteCarloConfig)

    @model_validator(mode="before")
    @classmethod
    def _partial_thresholds(cls, data):
        """``nav.strict.centre_t=0.4`` alone keeps strict's radius_t (and lenient its own)."""
        if isinstance(data, dict):
            for name, default in THRESHOLD_DEFAULTS.items():
                given = data.get(name)
                if isinstance(given, dict):
                    data = {**data, name: {**default, **given}}
        return data

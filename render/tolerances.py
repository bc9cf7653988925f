"""Named tolerances of lunarsim.render, used by the code and by its tests (one home).

Pixel tolerances are in pixels, metric ones in metres, radiometric ones relative.
"""

from __future__ import annotations

#: Residual [px] below which the iterative lens undistortion counts as converged.
UNDISTORT_RESIDUAL_PX = 1e-6
#: Newton iterations of the undistortion (numpy side; quadratic convergence).
UNDISTORT_ITERATIONS = 20
#: Newton iterations inside the render kernel (the residual is checked on the image grid
#: when the camera is built, so this many always reach UNDISTORT_RESIDUAL_PX there).
UNDISTORT_ITERATIONS_KERNEL = 8
#: Grid nodes per image side used to verify undistortion convergence when a camera is built.
UNDISTORT_CHECK_GRID = 33

#: Emissive-point test: intensity-weighted centroid vs Camera.project [px].
CENTROID_PX = 0.1
#: Geometric edge tests (shadow length, crater rim) [px].
EDGE_PX = 1.0
#: Flat-plane radiance vs analytic [relative].
RADIANCE_REL = 0.01
#: Rendered range vs analytic range [relative] (float32 geometry).
RANGE_REL = 1e-5

#: A rim point counts as visible when the range layer at its pixel is no shorter than the
#: point's own range minus this fraction of the crater diameter plus RIM_OCCLUSION_PX pixel
#: footprints (the rim crest of real terrain deviates from the ideal rim ellipse).
RIM_OCCLUSION_DIAMETER_FRACTION = 0.05
RIM_OCCLUSION_PX = 2.0
#: Rim points sampled per crater for visibility and for the distorted-ellipse fit.
RIM_SAMPLES = 64

#: Photons a PSF convolution may add or lose, relative to the image total (issue 12: float32
#: FFT round-off clipped at zero added up to 7.7e-5 around point sources).
PSF_ENERGY_REL = 1e-6

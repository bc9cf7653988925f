# Behavioural Monte Carlo of the reference landing's powered descent (PDI -> touchdown, ~855 s)
# at the cost the 100-runs-in-60-s target needs: filter covariance step 1 s (IMU increments
# pre-summed at 1 s), star tracker and altimeter decimated to 1 Hz, images at the scenario's
# 0.5 Hz. Everything else as configs/reference_landing.yaml.
#   lunarsim montecarlo configs/montecarlo/reference_landing_fast.yaml -o DIR --runs 100 --workers 2
include: ../reference_landing.yaml
nav:
  montecarlo:
    runs: 100
    start: pdi
    end: touchdown
    filter_overrides: {propagation_dt_s: 1.0}
    behaviour:
      star_tracker_rate_hz: 1.0
      altimeter_rate_hz: 1.0

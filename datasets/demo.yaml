# lunarsim demo: 30 frames of the approach phase of a powered descent to a mare site,
# 512 x 512, camera pointed at the landing site, finite sun at 35 deg elevation, Hapke
# photometry, EMVA 1288 sensor with auto exposure and motion blur from the real motion. `lunarsim demo` runs it.
name: demo
seed: 2026
terrain:
  site_lat_deg: 10.0
  site_lon_deg: 20.0
  relief:
    preset: mare
  craters:
    sfd: neukum
    surface_age_gyr: 3.5
illumination:
  sun_elevation_deg: 35.0
  sun_azimuth_deg: 100.0
  sun_model: disk
camera:
  width_px: 512
  height_px: 512
  fov_deg: 50.0
  sensor:
    exposure_mode: auto     # the 99.9th percentile at 80 % of the range
    exposure_s: 0.0005      # the first frame's
    auto_exposure:
      target_percentile: 99.9
render:
  spp: 4
trajectory:
  motion:
    kind: powered_descent
    periapsis_altitude_km: 15.0
  attitude:
    kind: nadir
  images:
    start_s: 706.0
    count: 30
    frame_rate_hz: 1.0
output:
  layers: [radiance, range, crater_id]
  patches:
    resolution_factor: 1.0
    max_cells: 1025

# The sun-elevation sweep (configs/sweeps/sun_elevation.yaml) at reduced size for a timing
# on a small machine: 4 sun elevations x 2 frames, 128 x 128, one sample per pixel.
# `lunarsim sweep benchmarks/sweep_sun_small.yaml -o /tmp/sweep-sun-small`
name: sun_elevation_small
base: ../configs/demo.yaml
set: [render.spp=1, camera.width_px=128, camera.height_px=128, output.patches.max_cells=513,
      "output.layers=[radiance]", trajectory.sensors.imu.rate_hz=100]
parameters:
  illumination.sun_elevation_deg: {range: [2, 90], count: 4}
frames_per_point: 2
start_s: [706, 735]
score: [detection, matching, fix]
seed: 14

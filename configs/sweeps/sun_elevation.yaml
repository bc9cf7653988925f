# Thesis study: crater detection and matching vs sun elevation, 2-90 deg (12 values x 20 frames,
# 512 x 512). Frames: the demo's powered-descent approach, image time drawn in [706, 735] s.
# `lunarsim sweep configs/sweeps/sun_elevation.yaml -o sweep-sun`
name: sun_elevation
base: ../demo.yaml
set: [render.spp=1]
parameters:
  illumination.sun_elevation_deg: {range: [2, 90], count: 12}
frames_per_point: 20
start_s: [706, 735]
score: [detection, matching, fix]
seed: 14

# Thesis study on old highlands: crater detection and matching vs sun elevation, 2-90 deg
# (12 values x 20 frames, 512 x 512), the demo's approach frames over a 3.9 Gyr highland
# terrain (relief preset `highlands`: LOLA median slope 7.5 deg at 17 m).
# `lunarsim sweep configs/sweeps/sun_elevation_highlands.yaml -o sweep-sun-highlands`
name: sun_elevation_highlands
base: ../demo.yaml
set: [render.spp=1, terrain.relief.preset=highlands, terrain.craters.surface_age_gyr=3.9]
parameters:
  illumination.sun_elevation_deg: {range: [2, 90], count: 12}
frames_per_point: 20
start_s: [706, 735]
score: [detection, matching, fix]
seed: 14

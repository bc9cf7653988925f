# Thesis study on highlands relief: execution time vs image content (crater density through
# the surface age), as execution_time.yaml, with the highland relief preset.
name: execution_time_highlands
base: ../demo.yaml
set: [render.spp=1, terrain.relief.preset=highlands]
parameters:
  terrain.craters.surface_age_gyr: {values: [0.1, 0.5, 1.0, 2.0, 3.5, 3.9]}
frames_per_point: 20
start_s: [706, 735]
score: [detection, matching, fix]
seed: 14

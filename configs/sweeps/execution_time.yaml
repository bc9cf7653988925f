# Thesis study: execution time vs image content. The crater density grows with the surface
# age (Neukum production function, capped at equilibrium); figure (e) gives the detector and
# matcher times per frame against it, figure (a) the rates.
name: execution_time
base: ../demo.yaml
set: [render.spp=1]
parameters:
  terrain.craters.surface_age_gyr: {values: [0.1, 0.5, 1.0, 2.0, 3.5, 3.9]}
frames_per_point: 20
start_s: [706, 735]
score: [detection, matching, fix]
seed: 14

# Thesis study on old highlands: image noise (SNR) swept by the sensor's read noise, as
# image_noise.yaml, over a 3.9 Gyr highland terrain (relief preset `highlands`).
name: image_noise_highlands
base: ../demo.yaml
set: [render.spp=1, terrain.relief.preset=highlands, terrain.craters.surface_age_gyr=3.9]
parameters:
  camera.sensor.read_noise_e: {values: [1, 10, 30, 100, 300, 1000]}
frames_per_point: 20
start_s: [706, 735]
score: [detection, matching, fix]
seed: 14

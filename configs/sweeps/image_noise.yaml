# Thesis study: image noise (SNR). The read noise of the sensor sets the SNR of the dark and
# mid tones (auto exposure keeps the signal at the target); 10 e- is the default sensor.
# Each row has the frame's SNR (mean signal electrons over the terrain / temporal noise,
# EMVA 1288: lunarsim.nav.snr); `x: snr` draws the figures against the points' median SNR
# (use --set x=camera.sensor.read_noise_e for the read noise axis).
name: image_noise
base: ../demo.yaml
set: [render.spp=1]
parameters:
  camera.sensor.read_noise_e: {values: [1, 10, 30, 100, 300, 1000]}
x: snr
frames_per_point: 20
start_s: [706, 735]
score: [detection, matching, fix]
seed: 14

# Thesis study: motion blur. Blur comes from the real motion over the exposure (the renderer
# integrates between the shutter-open and -close poses), so the exposure is swept (fixed
# exposure mode); the results table gives the blur of each frame in pixels
# (blur_translation_px, blur_rotation_px, blur_zoom_px). Braking phase: fast ground motion.
name: motion_blur
base: ../demo.yaml
set: [render.spp=4, camera.sensor.exposure_mode=fixed, trajectory.images.frame_rate_hz=0.5]
parameters:
  camera.sensor.exposure_s: {values: [0.0005, 0.002, 0.005, 0.01, 0.02, 0.05]}
frames_per_point: 20
start_s: [706, 735]
score: [detection, matching, fix]
seed: 14

# Thesis study: viewing angle. The nadir-pointing camera is tilted off nadir by off_nadir_deg
# towards the flight direction (the attitude law points the camera itself, so the mount's
# camera_tilt_deg does not change the view); the scene is the demo's approach.
name: viewing_angle
base: ../demo.yaml
set: [render.spp=1]
parameters:
  trajectory.attitude.off_nadir_deg: {values: [0, 10, 20, 30, 45, 60]}
frames_per_point: 20
start_s: [706, 735]
score: [detection, matching, fix]
seed: 14

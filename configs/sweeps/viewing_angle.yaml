# Thesis study: viewing angle. The camera is tilted off nadir by camera_tilt_deg (the mount
# towards +x_body); the scene is the demo's approach.
name: viewing_angle
base: ../demo.yaml
set: [render.spp=1]
parameters:
  trajectory.attitude.camera_tilt_deg: {values: [0, 10, 20, 30, 45, 60]}
frames_per_point: 20
start_s: [706, 735]
score: [detection, matching, fix]
seed: 14

# Thesis study on old highlands: viewing angle (camera tilted off nadir towards the flight
# direction), as viewing_angle.yaml, over a 3.9 Gyr highland terrain.
name: viewing_angle_highlands
base: ../demo.yaml
set: [render.spp=1, terrain.relief.preset=highlands, terrain.craters.surface_age_gyr=3.9]
parameters:
  trajectory.attitude.off_nadir_deg: {values: [0, 10, 20, 30, 45, 60]}
frames_per_point: 20
start_s: [706, 735]
score: [detection, matching, fix]
seed: 14

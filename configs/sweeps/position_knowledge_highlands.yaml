# Thesis study on old highlands: position-knowledge error of the predicted pose [m] at 50, 15
# and 10 km altitude, as position_knowledge.yaml, over a 3.9 Gyr highland terrain.
name: position_knowledge_highlands
base: ../orbit_100km.yaml
set: [camera.width_px=512, camera.height_px=512, render.spp=1, terrain.relief.preset=highlands, terrain.craters.surface_age_gyr=3.9]
parameters:
  nav.matching.pose_error_m: {values: [10, 30, 100, 300, 1000, 3000]}
  trajectory.motion.altitude_km: {values: [50, 15, 10]}
x: nav.matching.pose_error_m
frames_per_point: 20
start_s: [0, 60]
score: [detection, matching, fix]
seed: 14

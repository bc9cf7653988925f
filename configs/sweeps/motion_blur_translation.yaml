# Thesis study (§10.2): translational motion blur [px]: over each exposure the camera moves parallel to
# the image plane, along the flight direction, so that the boresight ground point smears by the
# swept number of pixels.
# The blur is prescribed on top of the trajectory (trajectory.images.blur,
# lunarsim.datasets.blur); the exposure, hence brightness and noise, is the same at every
# point, and labels keep the trajectory's mid-exposure pose. The results table's
# blur_translation_px measures the blur back from the poses (the swept value plus the
# trajectory's own, a few hundredths of a pixel). 16 spp (stratified): the samples of each
# pixel spread over the exposure, so a 16 px streak is sampled at 16 times, not 1.
# Frames: the demo's powered-descent approach, image time drawn in [706, 735] s, 512 x 512.
# `lunarsim sweep configs/sweeps/motion_blur_translation.yaml -o sweep-blur-translation`
name: motion_blur_translation
base: ../demo.yaml
set: [render.spp=16, render.sampler=stratified]
parameters:
  trajectory.images.blur.translation_blur_px: {values: [0, 1, 2, 4, 8, 16]}
frames_per_point: 10
start_s: [706, 735]
score: [detection, matching, fix]
seed: 14

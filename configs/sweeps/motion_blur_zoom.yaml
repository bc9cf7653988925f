# Thesis study (§10.2): zoom motion blur [px]: over each exposure the camera moves along its boresight
# (towards the ground) so that the image corners smear radially by the swept number of pixels
# (the centre stays sharp).
# The blur is prescribed on top of the trajectory (trajectory.images.blur,
# lunarsim.datasets.blur); the exposure, hence brightness and noise, is the same at every
# point, and labels keep the trajectory's mid-exposure pose. The results table's
# blur_zoom_px measures the blur back from the poses (the swept value plus the
# trajectory's own, a few hundredths of a pixel). 16 spp (stratified): the samples of each
# pixel spread over the exposure, so a 16 px streak is sampled at 16 times, not 1.
# Frames: the demo's powered-descent approach, image time drawn in [706, 735] s, 512 x 512.
# `lunarsim sweep configs/sweeps/motion_blur_zoom.yaml -o sweep-blur-zoom`
name: motion_blur_zoom
base: ../demo.yaml
set: [render.spp=16, render.sampler=stratified]
parameters:
  trajectory.images.blur.zoom_blur_px: {values: [0, 1, 2, 4, 8, 16]}
frames_per_point: 10
start_s: [706, 735]
score: [detection, matching, fix]
seed: 14

name: light_cas_refine
description: >-
  light_cas plus a refinement of the 1/2 stage's disparity before its upsampling: each pixel moves
  towards a learned mix of its neighbours' disparities, guided by the left image and the
  photometric error of the warped right image (an experiment; no weights ship for it).
base: light_cas
refinement: {channels: 12, dilations: [1, 2, 4, 8, 1, 1]}

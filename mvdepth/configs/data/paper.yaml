# The paper's depth mixture (weights = scene counts) and validation sets. Roots default to
# $MVDEPTH_DATA/<name>; see datasets/README.md for the layouts.
image_width: 518
views: [2, 24]
aspects: [0.33, 1.0]
# Normalisation: the mean distance of the camera centres to frame 0's is 1, over the S-1 other
# centres (others) or all S (all, frame 0's zero included): two readings of the paper's "mean
# distance of all camera centers" (docs/paper-fidelity.md).
centres: others
max_images: 48  # per GPU (VGGT)
num_workers: 8
train:
  - name: co3d
    root: ${oc.env:MVDEPTH_DATA,/data}/co3d
    weight: 34998
  - name: megasynth
    root: ${oc.env:MVDEPTH_DATA,/data}/megasynth
    weight: 65200
  - name: wildrgbd
    root: ${oc.env:MVDEPTH_DATA,/data}/wildrgbd
    weight: 23280
  - name: arkitscenes
    root: ${oc.env:MVDEPTH_DATA,/data}/arkitscenes/3dod
    weight: 4498
    options: {layout: 3dod}
val:  # fixed scenes and frames from datasets/<name>/val.json
  - name: co3d
    root: ${oc.env:MVDEPTH_DATA,/data}/co3d
    num_views: 8
    items: 2000
    image_size: [392, 518]
  - name: megasynth
    root: ${oc.env:MVDEPTH_DATA,/data}/megasynth
    num_views: 8
    items: 2000
    image_size: [518, 518]
  - name: arkitscenes
    root: ${oc.env:MVDEPTH_DATA,/data}/arkitscenes/3dod
    num_views: 8
    image_size: [392, 518]
    options: {layout: 3dod}

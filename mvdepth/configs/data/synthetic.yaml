# Procedural scenes (no files): mvdepth.data.synthetic.
image_width: 518
views: [2, 24]
aspects: [0.33, 1.0]
# Normalisation: the mean distance of the camera centres to frame 0's is 1, over the S-1 other
# centres (others) or all S (all, frame 0's zero included): two readings of the paper's "mean
# distance of all camera centers" (docs/paper-fidelity.md).
centres: others
max_images: 48
num_workers: 0
train:
  - name: synthetic
    weight: 1.0
    options: {trajectory: mixed, length: null}
val:
  - name: synthetic
    num_views: 4
    items: 16
    image_size: [392, 518]

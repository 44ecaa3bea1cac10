# Procedural scenes (no files): mvdepth.data.synthetic.
image_width: 518
views: [2, 24]
aspects: [0.33, 1.0]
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

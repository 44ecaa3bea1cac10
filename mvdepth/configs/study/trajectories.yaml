# Where does the camera help, and where does the decoupling? The small CPU setting with five
# camera trajectories (each with the 20x baseline range of experiment=study_small):
#   orbit: R and t change together (the paper's case for DPPE); pan: R only (one centre, the
#   scale comes from the depth rule); dolly, truck: t only; random: spread around the first view.
#   python tools/study.py trajectories --jobs 2 threads_per_run=1
experiment: study_small
pes: [rope, prope, dppe_tadd, dppe_dual]
seeds: [0, 1, 2]
factors:
  trajectory:
    orbit: [data.train.0.options.trajectory=orbit, data.val.0.options.trajectory=orbit]
    pan: [data.train.0.options.trajectory=pan, data.val.0.options.trajectory=pan]
    dolly: [data.train.0.options.trajectory=dolly, data.val.0.options.trajectory=dolly]
    truck: [data.train.0.options.trajectory=truck, data.val.0.options.trajectory=truck]
    random: [data.train.0.options.trajectory=random, data.val.0.options.trajectory=random]
metric: l1
ema: 0

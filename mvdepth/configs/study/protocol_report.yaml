# The reporting grid of docs/study-protocol.md ("Seeds and runs"): the four headline encodings,
# seeds 0-9, each at the learning rate its own sweep chose (protocol_tuning_orbit, "Selected
# lr"). Each final checkpoint is evaluated once on the 256-sample test split (primary endpoint
# test L1; secondary the scene-aligned test L1). Only S1 (orbits) for now: amendment 2 suspends
# S2's reporting runs until a revised S2 shows that the camera can matter there; its tests stay
# in the Holm families with p = 1 (hypotheses.settings), as the amendment says. 40 runs, about
# 3.5 hours two at a time on the 2-core EPYC; runs go seed by seed, so a study stopped part-way
# has whole seeds.
#   python tools/study.py protocol_report --jobs 2 threads_per_run=1 --results docs/results/protocol_report.jsonl
experiment: study_small
pes: [rope, prope, dppe_tadd, dppe_dual]
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
factors:
  setting:
    orbit: [data.train.0.options.trajectory=orbit]
pe_overrides:
  rope: [train.lr=1e-3]
  prope: [train.lr=3e-4]
  dppe_tadd: [train.lr=3e-3]
  dppe_dual: [train.lr=1e-3]
test_set: true
metric: l1
ema: 0
hypotheses:
  equivalence_margin: 0.02
  settings: [setting=orbit, setting=lookat]
  tests:
    - {id: H1a, encoding: prope, reference: rope}
    - {id: H1b, encoding: dppe_tadd, reference: rope}
    - {id: H1c, encoding: dppe_dual, reference: rope}
    - {id: H2, encoding: dppe_dual, reference: prope, equivalence: true}
    - {id: H3, encoding: dppe_tadd, reference: prope, equivalence: true}

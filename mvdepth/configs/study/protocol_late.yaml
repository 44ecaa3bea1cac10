# Late training, docs/study-protocol.md ("Late training", exploratory): prope and dppe_dual in
# S1 (orbits), 3 seeds, 10x the proxy's 1,300 steps (warm-up 10x too, the same decay over the
# last 90 %), each at the learning rate its S1 sweep chose (protocol_tuning_orbit: prope 3e-4,
# dppe_dual 1e-3), with the test curve of every saved checkpoint: does PRoPE saturate while DPPE
# keeps improving? Descriptive only. About 70-100 min a run beside another on the 2-core EPYC;
# an interrupted run resumes from its last checkpoint (resume=auto), finished ones are rows of
# the results file.
#   python tools/study.py protocol_late --jobs 2 threads_per_run=1 --results docs/results/protocol_late.jsonl
experiment: study_small
pes: [prope, dppe_dual]
seeds: [0, 1, 2]
overrides: [train.steps=13000, train.warmup_steps=300, train.val_every=500, train.save_every=1000]
pe_overrides:
  prope: [train.lr=3e-4]
  dppe_dual: [train.lr=1e-3]
test_set: true
test_curve: true
metric: l1
ema: 0

# The learning-rate sweep of docs/study-protocol.md ("Tuning"), setting S2 (look-at cameras, `lookat`): every
# headline encoding at lr 3e-4, 1e-3 and 3e-3, one run each with tuning seed 100 (not a
# reporting seed); each encoding then reports at the value with the lowest final validation L1
# (a tie within 0.5 % goes to the lower rate). Validation only: no test set is read here.
#   python tools/study.py protocol_tuning_lookat --jobs 2 threads_per_run=1 --results docs/results/protocol_tuning_lookat.jsonl
experiment: study_small
pes: [rope, prope, dppe_tadd, dppe_dual]
seeds: [100]
factors:
  lr:
    '3e-4': [train.lr=3e-4]
    '1e-3': [train.lr=1e-3]
    '3e-3': [train.lr=3e-3]
metric: l1
ema: 0
overrides: [data.train.0.options.trajectory=lookat, data.val.0.options.trajectory=lookat]
select: {factor: lr, tie: 0.005}   # the protocol's rule: the table names each encoding's rate

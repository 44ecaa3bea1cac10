# The paper's Tables 1-2 grid: qk x vo encodings in {none, 2D, P, P+2D}, on the small CPU
# setting (orbit trajectories with the 20x baseline range; 16 encodings x 3 seeds):
#   python tools/study.py ablation_qk_vo --jobs 2 threads_per_run=1
experiment: study_small
pes:
  - {name: 'qk_none__vo_none', qk: 'none', vo: 'none'}
  - {name: 'qk_none__vo_2D', qk: 'none', vo: '2D'}
  - {name: 'qk_none__vo_P', qk: 'none', vo: 'P'}
  - {name: 'qk_none__vo_P+2D', qk: 'none', vo: 'P+2D'}
  - {name: 'qk_2D__vo_none', qk: '2D', vo: 'none'}
  - {name: 'qk_2D__vo_2D', qk: '2D', vo: '2D'}
  - {name: 'qk_2D__vo_P', qk: '2D', vo: 'P'}
  - {name: 'qk_2D__vo_P+2D', qk: '2D', vo: 'P+2D'}
  - {name: 'qk_P__vo_none', qk: 'P', vo: 'none'}
  - {name: 'qk_P__vo_2D', qk: 'P', vo: '2D'}
  - {name: 'qk_P__vo_P', qk: 'P', vo: 'P'}
  - {name: 'qk_P__vo_P+2D', qk: 'P', vo: 'P+2D'}
  - {name: 'qk_P+2D__vo_none', qk: 'P+2D', vo: 'none'}
  - {name: 'qk_P+2D__vo_2D', qk: 'P+2D', vo: '2D'}
  - {name: 'qk_P+2D__vo_P', qk: 'P+2D', vo: 'P'}
  - {name: 'qk_P+2D__vo_P+2D', qk: 'P+2D', vo: 'P+2D'}
seeds: [0, 1, 2]
# rope and prope under their stream names (qk 2D, vo none is VGGT's RoPE; P+2D on both, PRoPE).
references: [qk_2D__vo_none, qk_P+2D__vo_P+2D]
metric: l1
ema: 0  # 1,300-step runs: the paper's 0.95 per 1k iterations would only add lag
# The grid is a 2^4 factorial: P and 2D in qk, P and 2D in vo, each in or out; the table adds
# each one's main effect and each pair's interaction.
design:  # full to empty, so the tables list qk P, qk 2D, vo P, vo 2D
  'qk_P+2D__vo_P+2D': ['qk P', 'qk 2D', 'vo P', 'vo 2D']
  'qk_P+2D__vo_P': ['qk P', 'qk 2D', 'vo P']
  'qk_P+2D__vo_2D': ['qk P', 'qk 2D', 'vo 2D']
  'qk_P+2D__vo_none': ['qk P', 'qk 2D']
  'qk_P__vo_P+2D': ['qk P', 'vo P', 'vo 2D']
  'qk_P__vo_P': ['qk P', 'vo P']
  'qk_P__vo_2D': ['qk P', 'vo 2D']
  'qk_P__vo_none': ['qk P']
  'qk_2D__vo_P+2D': ['qk 2D', 'vo P', 'vo 2D']
  'qk_2D__vo_P': ['qk 2D', 'vo P']
  'qk_2D__vo_2D': ['qk 2D', 'vo 2D']
  'qk_2D__vo_none': ['qk 2D']
  'qk_none__vo_P+2D': ['vo P', 'vo 2D']
  'qk_none__vo_P': ['vo P']
  'qk_none__vo_2D': ['vo 2D']
  'qk_none__vo_none': []

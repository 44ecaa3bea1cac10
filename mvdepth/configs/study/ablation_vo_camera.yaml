# The paper's Table 3: which camera components the value-output stream encodes (each +2D),
# with qk = P+2D, on the small CPU setting with orbit trajectories; Table 3's "None" column is
# vo_2D (RoPE only, no camera), and vo_none leaves the value-output stream plain:
#   python tools/study.py ablation_vo_camera --jobs 2 threads_per_run=1
experiment: study_small
pes:
  - {name: 'vo_KRt', qk: 'P+2D', vo: 'KRt+2D'}
  - {name: 'vo_Rt', qk: 'P+2D', vo: 'Rt+2D'}
  - {name: 'vo_KR', qk: 'P+2D', vo: 'KR+2D'}
  - {name: 'vo_Kt', qk: 'P+2D', vo: 'Kt+2D'}
  - {name: 'vo_K', qk: 'P+2D', vo: 'K+2D'}
  - {name: 'vo_R', qk: 'P+2D', vo: 'R+2D'}
  - {name: 'vo_t', qk: 'P+2D', vo: 't+2D'}
  - {name: 'vo_2D', qk: 'P+2D', vo: '2D'}
  - {name: 'vo_none', qk: 'P+2D', vo: 'none'}
seeds: [0, 1, 2]
# vo_KRt is PRoPE (P+2D on both streams); vo_2D is Table 3's None (no camera in vo). No rope here.
references: [vo_KRt, vo_2D]
metric: l1
ema: 0  # 1,300-step runs: the paper's 0.95 per 1k iterations would only add lag
# The eight vo with +2D are a 2^3 factorial in K, R and t (vo_2D has none; vo_none, without the
# 2D RoPE, is outside it): the table adds each part's main effect and each pair's interaction.
design:
  vo_KRt: [K, R, t]
  vo_Rt: [R, t]
  vo_KR: [K, R]
  vo_Kt: [K, t]
  vo_K: [K]
  vo_R: [R]
  vo_t: [t]
  vo_2D: []

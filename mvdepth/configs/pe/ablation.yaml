# Any point of the paper's ablation grid; set the two streams on the command line, e.g.
#   pe.qk=P+2D pe.vo=KR+2D      (Table 3: vo camera parts KRt, Rt, KR, Kt, K, R, t, each +2D)
#   pe.qk=2D pe.vo=P            (Tables 1-2: qk, vo in {none, 2D, P, P+2D})
# Syntax: terms joined by "+": none | 2D | KRt (=P) | Rt | KR | Kt | K | R | t | dual(<parts>)
# | tadd | tadd(<KR|R>,<Kt|t>). See mvdepth/pe/spec.py.
# Options: cameras frame|ray (UCPE's per-token ray frames; no K terms), rope_positions
# grid|angles (RoPE on ray elevation/azimuth x angle_scale), ray_map none|plucker|camray.
# The run is named from its streams (runs/<name>/qk_P+2D__vo_KR+2D-seed0); pe.name= renames it.
name: qk_${.qk}__vo_${.vo}
qk: P+2D
vo: P+2D
cameras: frame
rope_positions: grid
angle_scale: 1.0
ray_map: none

# Any point of the paper's ablation grid; set the two streams on the command line, e.g.
#   pe.qk=P+2D pe.vo=KR+2D      (Table 3: vo camera parts KRt, Rt, KR, Kt, K, R, t, each +2D)
#   pe.qk=2D pe.vo=P            (Tables 1-2: qk, vo in {none, 2D, P, P+2D})
# Syntax: terms joined by "+": none | 2D | KRt (=P) | Rt | KR | Kt | K | R | t | dual(<parts>)
# | tadd | tadd(<KR|R>,<Kt|t>). See mvdepth/pe/spec.py.
# Options: cameras frame|ray (UCPE's per-token ray frames; no K terms), rope_positions
# grid|angles (RoPE on ray elevation/azimuth x angle_scale), ray_map none|plucker|camray,
# tadd_attention joint|blockwise (tAdd on q/k: one softmax, the authors' code, or the paper's
# appendix A: rotation and translation scores with separate softmaxes, e.g. Table 4b's row
# pe.qk=tadd+2D pe.vo=tadd+2D pe.tadd_attention=blockwise).
# The run is named from its streams and any option off its default (runs/<name>/
# qk_P+2D__vo_KR+2D-seed0, ..._tadd_attention_blockwise-seed0); pe.name= renames it.
# The options below in this order:
name: ${ablation_name:${.qk},${.vo},${.cameras},${.rope_positions},${.angle_scale},${.ray_map},${.tadd_attention}}
qk: P+2D
vo: P+2D
cameras: frame
rope_positions: grid
angle_scale: 1.0
ray_map: none
tadd_attention: joint

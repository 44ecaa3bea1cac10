# Pixel-aligned Plücker baseline: per-pixel rays (direction, moment = camera centre x direction) in
# the normalised world frame, patchified and added to the patch tokens by a learned linear
# embedding that starts at zero (a converted VGGT model starts unchanged); VGGT's RoPE in
# attention. Options: ray_map=camray (rays in each camera's own frame, PRoPE's CamRay); the
# attention streams can be any (e.g. pe.qk=P+2D pe.vo=P+2D for Plücker + PRoPE).
name: plucker
qk: 2D
vo: none
ray_map: plucker

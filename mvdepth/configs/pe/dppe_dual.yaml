# DPPE dual: the dual projection matrix P^-T instead of P, on q/k and v/o.
name: dppe_dual
qk: dual(KRt)+2D
vo: dual(KRt)+2D

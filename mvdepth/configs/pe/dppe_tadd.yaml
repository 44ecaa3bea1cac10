# DPPE tAdd: PRoPE on q/k; on v/o, 6-blocks [rot | trans] with A = Kn R multiplied into rot and
# b = Kn t added to trans (the authors' code). The paper's text adds t without Kn: vo: tadd(KR,t)+2D
name: dppe_tadd
qk: KRt+2D
vo: tadd(KR,Kt)+2D

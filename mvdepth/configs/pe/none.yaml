# No positional encoding at all (plain attention).
name: none
qk: none
vo: none

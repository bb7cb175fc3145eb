# Always the zero action (the trivial agent of the timing benchmark).
type: zero

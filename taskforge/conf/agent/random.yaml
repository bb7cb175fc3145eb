# Uniform random actions.
type: random

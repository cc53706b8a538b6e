"""Training by backpropagation through the differentiable simulator (the paper's method):
`iteration` (the pieces of one iteration), `losses` (the physics-driven objective), `trainer`
(one iteration, top to bottom, and the loop)."""

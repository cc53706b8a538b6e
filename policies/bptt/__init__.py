"""Training by backpropagation through the differentiable simulator (the paper's method):
`config` (TrainConfig and presets), `losses` (the physics-driven objective), `trainer`
(one iteration, top to bottom, and the loop)."""

"""Named tolerances of the tests, each with the reason it is what it is."""

FLOAT64_SAME_MATH = 1e-12
"""Two float64 evaluations of the same formulas in another order (a Taichi kernel and
its PyTorch twin, one step): rounding differs in the last few bits only."""

FLOAT64_ROLLOUT_GRADIENT = 1e-9
"""Float64 gradients of a 40-step rollout by the kernel and by the twin: the chain rule
accumulates over the steps in a different order, and the attitude's normalisations
amplify the last-bit differences of each step."""

DECAY_LAW = 1e-9
"""The ratio of decayed to plain gradients against e^{-alpha dt m}: both gradients are
float64 sums over up to 150 steps whose rounding does not cancel in the ratio."""

GRADCHECK_EPS = 1e-6
GRADCHECK_ATOL = 1e-6
GRADCHECK_RTOL = 1e-5
"""torch.autograd.gradcheck in float64: central differences with step 1e-6 carry an
O(eps^2) truncation error times the third derivative and about 1e-10 of rounding."""

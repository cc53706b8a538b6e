"""The experiment's config moved to `policies.config` (TrainConfig is read by the
checkpoint, PPO and the evaluator, not only by BPTT); this name stays, as the same
module, for code written against taichi-quad 0.2.0."""
import sys

from .. import config

sys.modules[__name__] = config

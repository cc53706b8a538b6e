"""The one bound on a seed, for every command and config that takes one."""

MAX_SEED = 2**40
"""Largest seed a run or an evaluation takes (`TrainConfig.seed`, every `--seed`): the
seed mixers multiply it by constants below 2**22, which keeps their products below
2**63, the range of `torch.Generator.manual_seed`."""

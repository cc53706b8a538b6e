"""One seed mixer (`policies.seeds`): its streams reproduce the constants the shipped
runs and evaluations were drawn with, refuse malformed input, never wrap for a valid
seed; initial weights drawn from an explicit generator equal torch's default ones."""
import pytest
import torch

from policies import seeds
from policies.bptt.iteration import initial_policy
from policies.config import TrainConfig
from policies.network import CRNNPolicy
from policies.ppo.network import PPOActor
from policies.seeds import MAX_SEED, derive_seed


@pytest.mark.parametrize("stream, seed, indices, expected", [
    (seeds.POLICY_WEIGHTS, 7, (), 7),
    (seeds.TRAINING_ITERATION, 3, (5,), 3 * 1_000_003 + 5),
    (seeds.DATA_PARALLEL_RANK, 2**62 - 1, (3,), ((2**62 - 1) * 1_000_033 + 3) % 2**63),
    (seeds.PPO_RESUME, 4, (3,), 4 + 3 * 1_000_003),
    (seeds.EVALUATION_TASK, 2, (1, 4000), 2 * 7919 + 104_729 + 4000),
    (seeds.SCENE_FILE, 9, (7000,), 7009),
    (seeds.VELOCITY_DRIFT, 7, (), 7 + 2**41),
    (seeds.HELD_OUT_SCENES, 1, (), 7_777_778),
])
def test_streams_keep_the_published_constants(stream, seed, indices, expected):
    assert derive_seed(stream, seed, *indices) == expected


def test_a_valid_seed_never_wraps():
    """At MAX_SEED with the largest indices a run or an evaluation uses (iterations up to
    TrainConfig's bound, six task numbers, 100 m/s), every stream but the rank's (whose
    base is a drawn 62-bit seed) stays below 2**63 without the modulo."""
    largest = {seeds.TRAINING_ITERATION: (10**8,), seeds.PPO_RESUME: (10**8,),
               seeds.EVALUATION_TASK: (5, 100_000), seeds.SCENE_FILE: (100_000,),
               seeds.EXPLORATION_PUSH: (10**8,)}
    for stream in seeds.STREAMS:
        if stream is seeds.DATA_PARALLEL_RANK:
            continue
        indices = largest.get(stream, ())
        steps = sum(i * s for i, s in zip(indices, stream.strides, strict=True))
        plain = MAX_SEED * stream.multiplier + stream.offset + steps
        assert plain < 2**63 and derive_seed(stream, MAX_SEED, *indices) == plain, stream.name


def test_streams_have_distinct_names_and_refuse_bad_input():
    assert len({s.name for s in seeds.STREAMS}) == len(seeds.STREAMS)
    with pytest.raises(ValueError, match="takes 1 indices, got 0"):
        derive_seed(seeds.TRAINING_ITERATION, 0)
    with pytest.raises(ValueError, match="integers, got 1.5"):
        derive_seed(seeds.SCENE_FILE, 0, 1.5)
    with pytest.raises(ValueError, match="integers, got True"):
        derive_seed(seeds.POLICY_WEIGHTS, True)


def _weights(module):
    return [p.detach().clone() for p in module.state_dict().values()]


@pytest.mark.parametrize("make", [
    lambda g: CRNNPolicy(generator=g),
    lambda g: CRNNPolicy(use_velocity=False, first_stride=1, input_hw=(24, 32), generator=g),
    lambda g: PPOActor(hidden=64, generator=g),
])
def test_explicit_generator_gives_torchs_default_weights(make):
    """Weights drawn from a generator seeded with s are those torch's default
    initialisers draw after torch.manual_seed(s), and the global RNG is left alone."""
    torch.manual_seed(11)
    reference = _weights(make(None))
    torch.manual_seed(12345)
    before = torch.get_rng_state()
    drawn = _weights(make(torch.Generator().manual_seed(11)))
    assert torch.equal(torch.get_rng_state(), before)
    assert len(drawn) == len(reference) and all(torch.equal(a, b) for a, b in zip(drawn, reference, strict=True))
    other = _weights(make(torch.Generator().manual_seed(12)))
    assert not all(torch.equal(a, b) for a, b in zip(other, reference, strict=True))


def test_initial_policy_draws_from_the_runs_seed_only():
    torch.manual_seed(0)
    first = _weights(initial_policy(TrainConfig(seed=3)))
    torch.rand(5)   # the global RNG moves: the run's weights do not
    again = _weights(initial_policy(TrainConfig(seed=3)))
    assert all(torch.equal(a, b) for a, b in zip(first, again, strict=True))
    other = _weights(initial_policy(TrainConfig(seed=4)))
    assert not all(torch.equal(a, b) for a, b in zip(first, other, strict=True))

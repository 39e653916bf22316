"""Episode seeds of the toolkit's pipelines, in disjoint ranges.

A policy evaluated on a demonstration's own start state and goal measures memory, not skill, so
every pipeline draws its episode seeds from a range of its own (docs/pipelines.md, "Seeds"):

- demonstrations (``pipelines/collect.py``, the table): ``DEMO_SEED + attempt``, below ``DAGGER_SEED``;
- corrective rounds (``pipelines/dagger.py``): ``DAGGER_SEED + SEED_BLOCK * round + episode``;
- closed-loop evaluation: ``EVAL_SEED + SEED_BLOCK * seed + episode`` (:func:`eval_seed`).
"""

from __future__ import annotations

DEMO_SEED = 100_000
DAGGER_SEED = 500_000_000
EVAL_SEED = 1_000_000_000
#: episodes one evaluation seed (or one corrective round) may hold
SEED_BLOCK = 1_000_000


def eval_seed(seed: int, episode: int) -> int:
    """The env seed of ``episode`` of evaluation seed ``seed`` (``seed`` >= 0, ``episode`` < SEED_BLOCK)."""
    if seed < 0 or not 0 <= episode < SEED_BLOCK:
        raise ValueError(f"evaluation seed {seed} / episode {episode}: need seed >= 0 and 0 <= episode < {SEED_BLOCK}")
    return EVAL_SEED + SEED_BLOCK * int(seed) + int(episode)


def dagger_seed(round_: int, episode: int) -> int:
    """The env seed of ``episode`` of corrective round ``round_``."""
    if not 0 <= round_ < (EVAL_SEED - DAGGER_SEED) // SEED_BLOCK or not 0 <= episode < SEED_BLOCK:
        raise ValueError(f"dagger round {round_} / episode {episode} is outside the corrective seed range")
    return DAGGER_SEED + SEED_BLOCK * int(round_) + int(episode)


def check_training_seeds(first: int, count: int, what: str) -> None:
    """Refuse training episodes ``first .. first + count - 1`` that reach the evaluation range."""
    if first < 0 or first + count > EVAL_SEED:
        raise ValueError(f"{what}: seeds {first} to {first + count - 1} reach the evaluation seeds (>= {EVAL_SEED}); "
                         f"training episodes must stay below them")

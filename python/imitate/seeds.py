"""The seeds imitate derives, so Python can reproduce what a run or `imitate eval` did.

    episode_seed(base, j)   seed of episode j of a command whose seed is `base`
    eval_seed(seed)         the base of `imitate eval --seed SEED`'s episodes: episode j
                            resets with episode_seed(eval_seed(SEED), j)
"""

from ._imitate import episode_seed, eval_seed

__all__ = ["episode_seed", "eval_seed"]

"""The SORS paper's delayed-MuJoCo curves as numbers, for comparison tables (``plot --paper``).

Read off the published figure by eye (treat them as +-10 %): mean of 5 seeds, one deterministic
evaluation episode on the original dense reward every 10,000 env steps, EMA-smoothed, gym "-v3"
MuJoCo (this project runs the gymnasium "-v5" versions, whose scores are close but not equal).
Source: Memarian, Goo et al., IROS 2021, and the results figure of the authors' code
(hiwonjoon/IROS2021_SORS), as collected in ``../shared/reference/paper_results.md``.
"""

from __future__ import annotations

__all__ = ["PAPER", "PAPER_STEPS"]

PAPER_STEPS = (100_000, 200_000, 300_000, 1_000_000)

_TABLE = {  # env: {algo: returns at PAPER_STEPS}; algo names as the trainer's shorthand
    "hopper": {"sors": (950, 1650, 2100, 2850), "sac": (480, 720, 950, 2040), "sac_dense": (750, 1250, 1650, 2620)},
    "walker2d": {"sors": (700, 1300, 1800, 3100), "sac": (320, 370, 450, 1780), "sac_dense": (650, 1300, 1900, 3820)},
    "halfcheetah": {
        "sors": (1000, 2200, 2800, 4800),
        "sac": (800, 1450, 1850, 3200),
        "sac_dense": (3700, 4800, 5800, 8850),
    },
    "swimmer": {"sors": (5, 40, 85, 195), "sac": (20, 25, 28, 37), "sac_dense": (42, 45, 46, 47)},
    "ant": {"sors": (-100, 350, 850, 2850), "sac": (50, 150, 200, 450), "sac_dense": (800, 1400, 1800, 2970)},
    "humanoid": {"sors": (500, 650, 1000, 3300), "sac": (280, 280, 280, 280), "sac_dense": (500, 700, 1300, 3730)},
}

#: (env, algo) -> {env step: the paper's true return}
PAPER: dict[tuple[str, str], dict[int, float]] = {
    (env, algo): dict(zip(PAPER_STEPS, map(float, values)))
    for env, algos in _TABLE.items()
    for algo, values in algos.items()
}

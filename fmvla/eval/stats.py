"""Small-sample statistics for success rates: with 18 trials a cell's noise is large, so the tables say how
sure each difference is.

- `wilson_interval`: the 95% Wilson score interval of a binomial rate (sensible at 0/n and n/n, unlike the
  normal approximation).
- `fisher_one_sided`: Fisher's exact test, one-sided: the probability, if both cells had the same success
  rate, of row A doing at least this much better than row B given the pooled successes.
Pure Python (math.comb): no scipy dependency.
"""

from __future__ import annotations

import math


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """(low, high) as fractions in [0, 1]; trials must be positive."""
    if trials <= 0 or not 0 <= successes <= trials:
        raise ValueError(f"wilson_interval: need 0 <= successes <= trials and trials > 0, got {successes}/{trials}")
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def fisher_one_sided(successes_a: int, trials_a: int, successes_b: int, trials_b: int) -> float:
    """P(A's successes >= observed | the pooled successes, equal rates): small = A is better than B."""
    for s, n, name in ((successes_a, trials_a, "a"), (successes_b, trials_b, "b")):
        if n <= 0 or not 0 <= s <= n:
            raise ValueError(f"fisher_one_sided: cell {name} has {s}/{n}")
    pooled, total = successes_a + successes_b, trials_a + trials_b
    tail = sum(math.comb(trials_a, x) * math.comb(trials_b, pooled - x)
               for x in range(successes_a, min(pooled, trials_a) + 1))
    return tail / math.comb(total, pooled)

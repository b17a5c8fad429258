"""Wilson score intervals for success rates (small-n friendly, never outside [0, 1])."""

from __future__ import annotations

from scipy.stats import binomtest


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion, as fractions in [0, 1].

    `successes` of `n` trials; n == 0 gives the uninformative (0.0, 1.0).
    """
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"wilson_interval: need 0 <= successes <= n, got successes={successes} n={n}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"wilson_interval: confidence must be in (0, 1), got {confidence}")
    if n == 0:
        return 0.0, 1.0
    ci = binomtest(successes, n).proportion_ci(confidence_level=confidence, method="wilson")
    lo, hi = max(0.0, float(ci.low)), min(1.0, float(ci.high))
    # p = 0 or 1 give a bound of exactly 0 or 1 in theory; float rounding misses it by 1 ulp.
    return (0.0 if successes == 0 else lo), (1.0 if successes == n else hi)

"""Statistics over seeds shared by the sweep report (`dgps.tools.sweep_report`) and the learning
benchmark (`bench.learning`): the Student-t interval of a mean and the first iteration at which a
learning curve reaches a threshold. Each caller lays the numbers out in its own report.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import numpy as np

__all__ = ["Interval", "finite_values", "t_half_width", "t_interval", "first_iteration_below",
           "paired_equivalence"]


def _is_finite_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and math.isfinite(v)


def finite_values(values: Iterable) -> np.ndarray:
    """The finite numbers among `values` as float64 [n]: None, NaN, +-Inf and non-numbers dropped."""
    return np.asarray([v for v in values if _is_finite_number(v)], dtype=np.float64)


def t_half_width(std, n: int, confidence: float = 0.95):
    """Half width of the Student-t interval of a mean of n values with sample std `std` (ddof 1):
    t_{(1 + confidence) / 2, n - 1} * std / sqrt(n). `std` a number or an array (one per
    iteration, [T]); n >= 2."""
    from scipy import stats  # local: scipy costs ~0.3 s to import, and only intervals need it

    return stats.t.ppf(0.5 + confidence / 2, n - 1) * std / math.sqrt(n)


@dataclass(frozen=True)
class Interval:
    """Mean and Student-t interval of a 1-D sample: mean None for no value; half_width and std
    (ddof 1) None for fewer than two values."""
    n: int
    mean: float | None
    half_width: float | None
    std: float | None

    @property
    def lo(self) -> float | None:
        return None if self.half_width is None else self.mean - self.half_width

    @property
    def hi(self) -> float | None:
        return None if self.half_width is None else self.mean + self.half_width


def t_interval(values: Iterable, confidence: float = 0.95) -> Interval:
    """The `confidence` Student-t interval of the mean of the finite values (`finite_values`)."""
    x = finite_values(values)
    n = int(x.size)
    if n == 0:
        return Interval(0, None, None, None)
    mean = float(x.mean())
    if n == 1:
        return Interval(1, mean, None, None)
    s = float(x.std(ddof=1))
    return Interval(n, mean, float(t_half_width(s, n, confidence)), s)


def first_iteration_below(values, threshold: float, iterations=None, inclusive: bool = False) -> int | None:
    """The first iteration whose value is below `threshold` (or equal to it with inclusive=True);
    NaN never is. None: never.

    values: a learning curve [n]; iterations: the iteration number of each entry [n] (default its
    index). The sweep report's "within 0.1 m" counts 0.1 itself (inclusive), the learning
    benchmark's "below 0.10 m" does not."""
    v = np.asarray(values, dtype=np.float64)
    hit = np.flatnonzero(v <= threshold if inclusive else v < threshold)  # NaN compares False
    if not hit.size:
        return None
    return int(hit[0]) if iterations is None else int(np.asarray(iterations)[hit[0]])


def paired_equivalence(differences, margin: float, alpha: float = 0.05, power_target: float = 0.8) -> dict | None:
    """Two one-sided paired t-tests (TOST) of |mean difference| < margin, with their power.

    differences: per-seed a - b [n] (n >= 2); margin > 0, in the differences' units (e.g. 15 % of
    the baseline's mean). "p": the larger of the two one-sided p-values (equivalence is shown at
    level alpha when p < alpha); "power": the probability of showing it when the true difference
    is 0 and the spread is the observed one (the usual approximation 2 F(margin / se - t_crit) - 1,
    F the t distribution with n - 1 degrees of freedom); "detectable": the true difference a
    two-sided paired t-test at alpha finds with probability power_target at this spread and n
    ((t_{1 - alpha/2} + t_{power_target}) se). None for fewer than two values or margin <= 0."""
    from scipy import stats

    d = finite_values(differences)
    n = int(d.size)
    if n < 2 or not margin > 0:
        return None
    mean, sd = float(d.mean()), float(d.std(ddof=1))
    se = sd / math.sqrt(n)
    df = n - 1
    if se == 0.0:
        inside = abs(mean) < margin
        return {"n": n, "margin": margin, "mean_difference": mean, "p": 0.0 if inside else 1.0,
                "equivalent": inside, "power": 1.0, "detectable": 0.0, "alpha": alpha}
    p_lower = float(stats.t.sf((mean + margin) / se, df))  # H0: mean <= -margin
    p_upper = float(stats.t.cdf((mean - margin) / se, df))  # H0: mean >= +margin
    p = max(p_lower, p_upper)
    t_crit = float(stats.t.ppf(1 - alpha, df))
    power = max(0.0, 2.0 * float(stats.t.cdf(margin / se - t_crit, df)) - 1.0)
    detectable = (float(stats.t.ppf(1 - alpha / 2, df)) + float(stats.t.ppf(power_target, df))) * se
    return {"n": n, "margin": margin, "mean_difference": mean, "p": p, "equivalent": p < alpha,
            "power": power, "detectable": detectable, "alpha": alpha}

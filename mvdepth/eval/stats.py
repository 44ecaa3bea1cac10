"""The statistics of the pre-registered study protocol (``docs/study-protocol.md``).

Each comparison is a paired difference over seeds (encoding minus reference; runs of one seed
share their data stream): its mean, the two-sided paired t test and the t confidence interval
(:func:`paired_difference`), for some also the two one-sided tests of equivalence within a
margin (:func:`tost`); Holm's step-down correction over a family of tests (:func:`holm`); and
the verdict the protocol reads from the Holm-adjusted p values (:func:`verdict`).

Zero variance (every pair differs by the same amount, e.g. two deterministic runs): the standard
error is 0, so a t statistic ``(mean - mu0) / 0`` is defined as ``+-inf`` when its numerator is
not 0 and as 0 when it is; p values are then read from the t distribution as for any other t
(``+-inf`` gives a two-sided p of 0, ``0`` a two-sided p of 1 and a one-sided p of 0.5), and the
confidence interval is the single point ``(mean, mean)``. ``scipy.stats`` returns ``nan`` there.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import overload

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats as _scipy_stats

__all__ = ["PairedDifference", "Tost", "holm", "paired_difference", "tost", "verdict"]


@dataclass(frozen=True)
class PairedDifference:
    """A paired difference ``a - b`` over ``n`` pairs.

    Attributes:
        n: The number of pairs.
        mean: The mean of ``a - b``.
        std: The sample standard deviation of ``a - b`` (``ddof=1``).
        t: The paired t statistic ``mean / (std / sqrt(n))`` (see the module docstring for
            ``std == 0``).
        p: The two-sided p value of H0: mean difference = 0 (t distribution, ``n - 1``
            degrees of freedom).
        ci: ``(low, high)``, the ``confidence`` t interval of the mean difference.
        confidence: The confidence level of ``ci``.
    """

    n: int
    mean: float
    std: float
    t: float
    p: float
    ci: tuple[float, float]
    confidence: float = 0.95


@dataclass(frozen=True)
class Tost:
    """The two one-sided paired t tests of equivalence of ``a`` and ``b`` within ``+-margin``.

    Attributes:
        n: The number of pairs.
        mean: The mean of ``a - b``.
        margin: The equivalence margin (> 0, in the units of the values).
        t_lower: ``(mean + margin) / se``, the statistic of H0: mean difference <= -margin.
        t_upper: ``(mean - margin) / se``, the statistic of H0: mean difference >= +margin.
        p_lower: The one-sided p value of H0: mean difference <= -margin (against greater).
        p_upper: The one-sided p value of H0: mean difference >= +margin (against less).
        p: The TOST p value, ``max(p_lower, p_upper)``: equivalence is shown at level alpha
            when both one-sided tests reject, i.e. when ``p < alpha``.
    """

    n: int
    mean: float
    margin: float
    t_lower: float
    t_upper: float
    p_lower: float
    p_upper: float
    p: float

    def equivalent_at(self, alpha: float = 0.05) -> bool:
        """Whether both one-sided tests reject at ``alpha`` (unadjusted; for a family of
        tests, compare the :func:`holm`-adjusted :attr:`p` with alpha instead)."""
        return self.p < alpha


def _differences(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """``a - b`` as a float array of shape ``(n,)``, checked: 1-D, the same shape, n >= 2,
    finite. Raises ValueError naming the problem."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.ndim != 1 or b.ndim != 1:
        raise ValueError(
            f"paired values must be 1-D arrays (one value per seed), got shapes {a.shape} "
            f"and {b.shape}"
        )
    if a.shape != b.shape:
        raise ValueError(
            f"paired values must have one value per pair in each array, got {len(a)} and "
            f"{len(b)} values"
        )
    if len(a) < 2:
        raise ValueError(f"a paired t test needs at least 2 pairs, got {len(a)}")
    bad = np.flatnonzero(~(np.isfinite(a) & np.isfinite(b)))
    if len(bad):
        raise ValueError(
            f"paired values must be finite, got non-finite values at pairs {bad.tolist()}"
        )
    return a - b


def _mean_std(diff: np.ndarray) -> tuple[float, float]:
    """Mean and sample std of ``diff``; exactly ``(diff[0], 0.0)`` when all are equal (a
    float mean of equal values can be off in the last digit, giving a spurious tiny std)."""
    if np.all(diff == diff[0]):
        return float(diff[0]), 0.0
    return float(diff.mean()), float(diff.std(ddof=1))


def _t(numerator: float, se: float) -> float:
    """``numerator / se``, with ``+-inf`` for ``se == 0`` and ``numerator != 0``, else 0."""
    if se > 0:
        return numerator / se
    return math.copysign(math.inf, numerator) if numerator != 0 else 0.0


def paired_difference(a: ArrayLike, b: ArrayLike, confidence: float = 0.95) -> PairedDifference:
    """The paired t analysis of ``a - b``.

    Args:
        a: Values of shape ``(n,)``, e.g. an encoding's final L1 per seed.
        b: Values of shape ``(n,)`` paired with ``a`` by index (the same seeds, same order).
        confidence: The level of the confidence interval, in (0, 1).

    Returns:
        A :class:`PairedDifference`: the mean of ``a - b``, its std, the t statistic, the
        two-sided p value (``n - 1`` degrees of freedom) and the t confidence interval.

    Raises:
        ValueError: for arrays that are not 1-D or not of one shape, fewer than 2 pairs,
            non-finite values, or ``confidence`` outside (0, 1).
    """
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    diff = _differences(a, b)
    n = len(diff)
    mean, std = _mean_std(diff)
    se = std / math.sqrt(n)
    t = _t(mean, se)
    p = float(2 * _scipy_stats.t.sf(abs(t), n - 1))
    half = float(_scipy_stats.t.ppf((1 + confidence) / 2, n - 1)) * se
    return PairedDifference(n, mean, std, t, min(p, 1.0), (mean - half, mean + half), confidence)


def tost(a: ArrayLike, b: ArrayLike, margin: float) -> Tost:
    """Two one-sided paired t tests (TOST) of the equivalence of ``a`` and ``b`` within
    ``+-margin``: H0 mean(a - b) <= -margin, and H0 mean(a - b) >= +margin.

    Args:
        a: Values of shape ``(n,)``.
        b: Values of shape ``(n,)`` paired with ``a`` by index.
        margin: The equivalence margin, > 0, in the units of the values (the protocol's 2 %
            of the reference's mean is ``0.02 * mean(b)``).

    Returns:
        A :class:`Tost` with both one-sided p values and the TOST p value (their maximum).

    Raises:
        ValueError: as :func:`paired_difference`, and for a margin that is not finite and > 0.
    """
    if not (math.isfinite(margin) and margin > 0):
        raise ValueError(f"an equivalence margin must be finite and > 0, got {margin}")
    diff = _differences(a, b)
    n = len(diff)
    mean, std = _mean_std(diff)
    se = std / math.sqrt(n)
    t_lower, t_upper = _t(mean + margin, se), _t(mean - margin, se)
    p_lower = float(_scipy_stats.t.sf(t_lower, n - 1))
    p_upper = float(_scipy_stats.t.cdf(t_upper, n - 1))
    return Tost(n, mean, float(margin), t_lower, t_upper, p_lower, p_upper, max(p_lower, p_upper))


@overload
def holm(pvalues: Mapping[str, float]) -> dict[str, float]: ...
@overload
def holm(pvalues: Sequence[float] | np.ndarray) -> np.ndarray: ...


def holm(
    pvalues: Mapping[str, float] | Sequence[float] | np.ndarray,
) -> dict[str, float] | np.ndarray:
    """Holm-Bonferroni adjusted p values of one family of ``m`` tests, in the input order.

    The i-th smallest p value (i = 1..m) is scaled by ``m - i + 1``, made non-decreasing along
    the sorted order (step-down: an adjusted p value is never below a smaller p value's) and
    capped at 1. Rejecting the tests whose adjusted p is below alpha controls the family-wise
    error rate at alpha. Tied p values get the same adjusted value.

    Args:
        pvalues: A mapping ``{name: p}`` or a sequence of shape ``(m,)``, each in [0, 1].

    Returns:
        ``{name: adjusted p}`` in the mapping's order for a mapping; otherwise an array of
        shape ``(m,)`` in the input order.

    Raises:
        ValueError: for a p value that is not a number in [0, 1], or a sequence not 1-D.
    """
    if isinstance(pvalues, Mapping):
        names = list(pvalues)
        return dict(zip(names, holm([pvalues[k] for k in names]).tolist(), strict=True))
    p = np.asarray(pvalues, dtype=float)
    if p.ndim != 1:
        raise ValueError(f"p values must be a 1-D sequence, got shape {p.shape}")
    bad = np.flatnonzero(~((p >= 0) & (p <= 1)))  # also catches nan
    if len(bad):
        raise ValueError(f"p values must be in [0, 1], got {p[bad].tolist()} at {bad.tolist()}")
    m = len(p)
    order = np.argsort(p, kind="stable")
    stepped = np.maximum.accumulate((m - np.arange(m)) * p[order])
    adjusted = np.empty(m)
    adjusted[order] = np.minimum(stepped, 1.0)
    return adjusted


def verdict(
    mean_difference: float,
    p_difference: float,
    p_equivalence: float | None = None,
    alpha: float = 0.05,
    lower_is_better: bool = True,
) -> str:
    """The protocol's verdict on one comparison, from its Holm-ADJUSTED p values.

    Args:
        mean_difference: The mean of encoding minus reference.
        p_difference: The Holm-adjusted p value of the two-sided difference test.
        p_equivalence: The Holm-adjusted TOST p value, or None for a comparison without an
            equivalence test.
        alpha: The family-wise level.
        lower_is_better: Whether a negative difference is an improvement (an error metric).

    Returns:
        ``"better"`` / ``"worse"``: a significant difference (``p_difference < alpha``) in that
        direction; ``"equivalent"``: equivalence shown (``p_equivalence < alpha``) without a
        significant difference; ``"better, within the margin"`` / ``"worse, within the
        margin"``: both (the protocol reports a significant difference inside the margin as
        both); otherwise ``"inconclusive"`` (a non-significant difference is never read as
        "no difference").
    """
    significant = p_difference < alpha and mean_difference != 0
    equivalent = p_equivalence is not None and p_equivalence < alpha
    if significant:
        direction = "better" if (mean_difference < 0) == lower_is_better else "worse"
        return f"{direction}, within the margin" if equivalent else direction
    return "equivalent" if equivalent else "inconclusive"

"""Interval estimates and paired tests for success rates (numpy and the standard library only).

All rates here are proportions in [0, 1]; the report converts them to percentages.

- :func:`wilson_interval`: Wilson score interval of one binomial proportion (a cell, a suite).
- :func:`macro_average_interval`: interval of the macro average over suites (strata), by a
  stratified bootstrap: every suite's episodes are resampled with replacement on their own.
- :func:`pair_outcomes`: joins two runs' per-episode outcomes on the episode identity and refuses
  (:class:`PairingError`) when the episodes are not the same.
- :func:`mcnemar_exact_p`: exact two-sided McNemar test (a binomial test on the discordant pairs).
- :func:`paired_bootstrap`: interval of a paired difference of (macro-averaged) rates and of their
  ratio (retention), resampling pairs within each suite.
- :func:`mcnemar_power` / :func:`min_detectable_difference`: the smallest difference the exact
  McNemar test detects with 80% power.

Every bootstrap takes a seed and builds its own generator, so a report is reproducible whatever
order its numbers are computed in.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

Z95 = 1.959963984540054
"""Two-sided 95% standard normal quantile."""

DEFAULT_N_BOOT = 10_000
"""Bootstrap resamples of every interval in the report."""

DEFAULT_SEED = 0
"""Seed of every bootstrap in the report."""

EXACT_POWER_MAX_PAIRS = 2000
"""Up to this many pairs the McNemar power is computed exactly; above it, by normal approximation."""


class PairingError(ValueError):
    """Two runs' episodes cannot be paired (the message says which episodes differ and how)."""


def _normal_cdf(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def _normal_quantile(p: float) -> float:
    """Inverse standard normal CDF by bisection on :func:`math.erf` (exact to ~1e-12)."""
    lo, hi = -12.0, 12.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if _normal_cdf(mid) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


# -- one proportion -------------------------------------------------------------------------------


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion.

    ``(p + z^2/2n +- z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)`` with ``p = successes / n``.
    Unlike the normal (Wald) interval it stays inside [0, 1] and is not empty at 0/n or n/n
    (0 of 5 gives [0, 0.434]).

    Args:
        successes: Number of successes (0 <= successes <= n).
        n: Number of trials.
        z: Normal quantile (1.96 for 95%).

    Returns:
        ``(low, high)`` as proportions; ``(nan, nan)`` for ``n == 0``.

    Raises:
        ValueError: If the counts are negative or ``successes > n``.
    """
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"wilson_interval needs 0 <= successes <= n, got {successes} of {n}.")
    if n == 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return (low, high)


def stratified_wilson_interval(counts: Sequence[tuple[int, int]], z: float = Z95) -> tuple[float, float]:
    """Wilson interval of the macro average of several proportions (Yan and Su, 2010).

    Wilson's formula applied to the unweighted mean of the strata's rates with the effective
    sample size ``1 / sum_s(w_s^2 / n_s)``, ``w_s = 1 / S`` (equal to the pooled n when every
    stratum has the same size).

    Args:
        counts: ``(successes, n)`` per stratum, every ``n > 0``.
    """
    counts = [(int(k), int(n)) for k, n in counts]
    if not counts or any(n <= 0 for _, n in counts):
        return (float("nan"), float("nan"))
    w = 1.0 / len(counts)
    p = sum(k / n for k, n in counts) * w
    n_eff = 1.0 / sum(w * w / n for _, n in counts)
    denom = 1.0 + z * z / n_eff
    centre = (p + z * z / (2 * n_eff)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n_eff + z * z / (4 * n_eff * n_eff))
    low = 0.0 if all(k == 0 for k, _ in counts) else max(0.0, centre - half)
    high = 1.0 if all(k == n for k, n in counts) else min(1.0, centre + half)
    return (low, high)


def macro_average_interval(
    counts: Sequence[tuple[int, int]],
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = DEFAULT_SEED,
    level: float = 0.95,
) -> tuple[float, float]:
    """95% interval of the macro average of per-suite success rates (stratified bootstrap).

    Each resample redraws every suite's ``n_s`` episodes with replacement from that suite alone
    (equivalently ``Binomial(n_s, k_s / n_s)`` successes), so each suite keeps its own sample size;
    the interval is the 2.5 / 97.5 percentiles of the resampled macro averages. Special cases:
    one suite gives its :func:`wilson_interval`; when the resamples have no spread at all (every
    suite's episodes all succeeded or all failed, where a bootstrap cannot see any uncertainty)
    the :func:`stratified_wilson_interval` is returned instead.

    Args:
        counts: ``(successes, n)`` per suite.
        n_boot: Number of resamples.
        seed: Seed of the resampling generator (same seed, same interval).
        level: Coverage.

    Returns:
        ``(low, high)`` as proportions; ``(nan, nan)`` without data.
    """
    counts = [(int(k), int(n)) for k, n in counts if int(n) > 0]
    if not counts:
        return (float("nan"), float("nan"))
    if len(counts) == 1:
        return wilson_interval(*counts[0], z=_normal_quantile(0.5 + level / 2))
    rng = np.random.default_rng(seed)
    draws = np.stack([rng.binomial(n, k / n, size=n_boot) / n for k, n in counts])  # [S, n_boot]
    means = draws.mean(axis=0)
    if np.ptp(means) == 0:
        return stratified_wilson_interval(counts, z=_normal_quantile(0.5 + level / 2))
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(means, [tail, 100 - tail])
    return (float(low), float(high))


# -- pairing --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeOutcome:
    """One evaluated episode: what makes it the same episode in another run, and its result.

    Attributes:
        key: Where it sits in the evaluation: ``(suite, task_id, episode index within the task)``.
        identity: What must match in a paired run: e.g. reset seed, initial state, perturbation
            seed. ``None`` values mean "not known"; an unknown value cannot be checked, so it fails
            the pairing.
        success: Whether the episode succeeded.
    """

    key: tuple[Hashable, ...]
    identity: Mapping[str, Hashable]
    success: bool


def _difference(va: Hashable, vb: Hashable, names: tuple[str, str]) -> str:
    """``va`` vs ``vb`` for a message; for tuples of ``(name, value)`` items only the items that differ."""
    if isinstance(va, tuple) and isinstance(vb, tuple):
        try:
            da, db = dict(va), dict(vb)
        except (TypeError, ValueError):
            da = db = None
        if da is not None and db is not None:
            keys = sorted(k for k in set(da) | set(db) if da.get(k) != db.get(k))
            return ", ".join(f"{k}: {da.get(k)!r} in {names[0]}, {db.get(k)!r} in {names[1]}" for k in keys)
    return f"{va!r} in {names[0]}, {vb!r} in {names[1]}"


def pair_outcomes(
    a: Sequence[EpisodeOutcome],
    b: Sequence[EpisodeOutcome],
    check: Sequence[str],
    names: tuple[str, str] = ("A", "B"),
) -> list[tuple[tuple[Hashable, ...], bool, bool]]:
    """Join two runs' outcomes episode by episode, checking that they are the same episodes.

    Args:
        a: Outcomes of the first run.
        b: Outcomes of the second run.
        check: Identity fields that must be known and equal in both (e.g. ``("reset_seed",
            "init_state")``).
        names: Names of the two runs for the error messages.

    Returns:
        ``(key, success_a, success_b)`` per episode, sorted by key.

    Raises:
        PairingError: If either run has an episode the other lacks, a key twice, or an identity
            field that is unknown or differs (the message names the first such episode).
    """
    maps = []
    for name, outcomes in zip(names, (a, b), strict=True):
        m: dict[tuple[Hashable, ...], EpisodeOutcome] = {}
        for o in outcomes:
            if o.key in m:
                raise PairingError(f"{name} has episode {o.key} twice.")
            m[o.key] = o
        maps.append(m)
    ma, mb = maps
    if not ma:
        raise PairingError(f"{names[0]} has no per-episode outcomes.")
    only_a, only_b = sorted(set(ma) - set(mb), key=repr), sorted(set(mb) - set(ma), key=repr)
    if only_a or only_b:
        raise PairingError(
            f"different episodes: {len(only_a)} only in {names[0]} (e.g. {only_a[:1]}), "
            f"{len(only_b)} only in {names[1]} (e.g. {only_b[:1]})."
        )
    out = []
    for key in sorted(ma, key=repr):
        ea, eb = ma[key], mb[key]
        for field in check:
            va, vb = ea.identity.get(field), eb.identity.get(field)
            if va is None or vb is None:
                missing = names[0] if va is None else names[1]
                raise PairingError(f"episode {key}: {field} is not recorded for {missing}.")
            if va != vb:
                raise PairingError(f"episode {key}: {field} differs ({_difference(va, vb, names)}).")
        out.append((key, ea.success, eb.success))
    return out


# -- paired test and intervals --------------------------------------------------------------------


def mcnemar_exact_p(b: int, c: int) -> float:
    """Exact two-sided McNemar p-value from the discordant pair counts.

    Under the null hypothesis each of the ``m = b + c`` discordant pairs falls either way with
    probability 1/2, so ``p = min(1, 2 * sum_{i <= min(b, c)} C(m, i) / 2^m)`` (the two-sided
    binomial test); 1.0 when there is no discordant pair. Concordant pairs carry no information.

    Args:
        b: Pairs where the first run succeeded and the second failed.
        c: Pairs where the first run failed and the second succeeded.
    """
    if b < 0 or c < 0:
        raise ValueError(f"Discordant counts must be >= 0, got b={b}, c={c}.")
    m = b + c
    if m == 0:
        return 1.0
    tail = sum(math.comb(m, i) for i in range(min(b, c) + 1))
    return min(1.0, 2 * tail / 2**m)


@dataclass(frozen=True)
class PairedResult:
    """A paired comparison of two runs (rates as proportions, ``difference = rate_a - rate_b``).

    Attributes:
        n_pairs: Paired episodes (all strata).
        rate_a: Macro average of the first run's per-stratum rates.
        rate_b: The same for the second run.
        difference: ``rate_a - rate_b``.
        difference_ci: Paired stratified bootstrap interval of the difference.
        discordant: ``(b, c)``: pairs with only the first / only the second run succeeding, pooled.
        p_value: Exact McNemar p on the pooled discordant pairs.
        ratio: ``rate_b / rate_a`` (retention when a is clean and b perturbed); None if ``rate_a`` is 0.
        ratio_ci: Bootstrap interval of the ratio (resamples with ``rate_a = 0`` left out); None as above.
    """

    n_pairs: int
    rate_a: float
    rate_b: float
    difference: float
    difference_ci: tuple[float, float]
    discordant: tuple[int, int]
    p_value: float
    ratio: float | None
    ratio_ci: tuple[float, float] | None


def _percentiles(x: np.ndarray, level: float) -> tuple[float, float]:
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(x, [tail, 100 - tail])
    return (float(low), float(high))


def paired_bootstrap(
    strata: Sequence[Sequence[tuple[bool, bool]]],
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = DEFAULT_SEED,
    level: float = 0.95,
) -> PairedResult:
    """Paired comparison of two runs over one or more strata (suites).

    The statistic is the difference of the macro averages over the strata (one stratum: the
    difference of the two rates). Each bootstrap resample draws, within every stratum, its ``n_s``
    pairs with replacement (a multinomial draw over the four outcome pairs), so the pairing and
    every stratum's size are kept; the interval is the percentile interval. The McNemar test uses
    the discordant pairs of all strata pooled (with equal stratum sizes the pooled and the macro
    difference coincide).

    Args:
        strata: Per stratum, the ``(success_a, success_b)`` pairs.
        n_boot: Number of resamples.
        seed: Seed of the resampling generator.
        level: Coverage.

    Raises:
        ValueError: If there are no pairs.
    """
    strata = [list(s) for s in strata if len(s)]
    if not strata:
        raise ValueError("paired_bootstrap needs at least one pair.")
    rng = np.random.default_rng(seed)
    boot_a = np.zeros(n_boot)
    boot_b = np.zeros(n_boot)
    rate_a = rate_b = 0.0
    b_total = c_total = 0
    for pairs in strata:
        arr = np.asarray(pairs, dtype=bool)
        n = len(arr)
        types = np.array(
            [np.sum(arr[:, 0] & arr[:, 1]), np.sum(arr[:, 0] & ~arr[:, 1]), np.sum(~arr[:, 0] & arr[:, 1])]
        )
        types = np.append(types, n - types.sum())  # 11, 10, 01, 00
        draws = rng.multinomial(n, types / n, size=n_boot)
        boot_a += (draws[:, 0] + draws[:, 1]) / n
        boot_b += (draws[:, 0] + draws[:, 2]) / n
        rate_a += (types[0] + types[1]) / n
        rate_b += (types[0] + types[2]) / n
        b_total += int(types[1])
        c_total += int(types[2])
    s = len(strata)
    rate_a, rate_b, boot_a, boot_b = rate_a / s, rate_b / s, boot_a / s, boot_b / s
    ratio = ratio_ci = None
    if rate_a > 0:
        ratio = rate_b / rate_a
        ok = boot_a > 0
        ratio_ci = _percentiles(boot_b[ok] / boot_a[ok], level)
    return PairedResult(
        n_pairs=sum(len(p) for p in strata),
        rate_a=rate_a,
        rate_b=rate_b,
        difference=rate_a - rate_b,
        difference_ci=_percentiles(boot_a - boot_b, level),
        discordant=(b_total, c_total),
        p_value=mcnemar_exact_p(b_total, c_total),
        ratio=ratio,
        ratio_ci=ratio_ci,
    )


def unpaired_difference_interval(
    counts_a: Sequence[tuple[int, int]],
    counts_b: Sequence[tuple[int, int]],
    n_boot: int = DEFAULT_N_BOOT,
    seed: int = DEFAULT_SEED,
    level: float = 0.95,
) -> tuple[float, float]:
    """Interval of ``macro_average(a) - macro_average(b)`` treating the runs as independent samples.

    For runs whose episodes cannot be paired: each run's suites are resampled on their own
    (binomial draws), as in :func:`macro_average_interval`.
    """
    rng = np.random.default_rng(seed)

    def boot(counts: Sequence[tuple[int, int]]) -> np.ndarray:
        counts = [(int(k), int(n)) for k, n in counts if n > 0]
        return np.stack([rng.binomial(n, k / n, size=n_boot) / n for k, n in counts]).mean(axis=0)

    return _percentiles(boot(counts_a) - boot(counts_b), level)


# -- power and minimum detectable difference ------------------------------------------------------


@lru_cache(maxsize=64)
def _critical_values(n: int, alpha: float) -> np.ndarray:
    """For m = 0..n discordant pairs, the largest k with exact McNemar p(k, m - k) <= alpha (-1 if none).

    The binomial(m, 1/2) tails are summed in floating point, with a relative margin of 1e-9 so
    that a p-value equal to ``alpha`` counts as a rejection, as in :func:`mcnemar_exact_p`.
    """
    log_fact = np.concatenate([[0.0], np.cumsum(np.log(np.arange(1, n + 1)))])
    out = np.full(n + 1, -1, dtype=np.int64)
    for m in range(1, n + 1):
        k = np.arange(m // 2 + 1)
        tail = np.cumsum(np.exp(log_fact[m] - log_fact[k] - log_fact[m - k] - m * math.log(2.0)))
        ok = np.flatnonzero(2 * tail <= alpha * (1 + 1e-9))
        out[m] = ok[-1] if ok.size else -1
    return out


def _log_binom_pmf(n: np.ndarray, k: np.ndarray, p: float, log_fact: np.ndarray) -> np.ndarray:
    """log Binomial(k; n, p) elementwise (0 <= k <= n), with p = 0 or 1 handled exactly."""
    logc = log_fact[n] - log_fact[k] - log_fact[n - k]
    lp = k * math.log(p) if p > 0 else np.where(k == 0, 0.0, -np.inf)
    lq = (n - k) * math.log1p(-p) if p < 1 else np.where(n - k == 0, 0.0, -np.inf)
    return logc + lp + lq


def mcnemar_power(n: int, p10: float, p01: float, alpha: float = 0.05) -> float:
    """Power of the two-sided exact McNemar test with ``n`` pairs.

    Pairs fall into the discordant cells with probabilities ``p10`` (only the first run succeeds)
    and ``p01``. Up to :data:`EXACT_POWER_MAX_PAIRS` pairs the power is exact (to 1e-10): the
    number of discordant pairs ``m ~ Binomial(n, p10 + p01)`` (values of ``m`` beyond 9 standard
    deviations of its mean left out), given ``m`` the count ``b ~ Binomial(m, p10 / (p10 +
    p01))``, and the test rejects where :func:`mcnemar_exact_p` ``<= alpha``. Above it, the normal
    approximation of Connor (1987): ``Phi((sqrt(n) d - z_{alpha/2} sqrt(psi)) / sqrt(psi - d^2))``
    with ``d = p10 - p01`` and ``psi = p10 + p01``.
    """
    psi, d = p10 + p01, abs(p10 - p01)
    if n <= 0 or psi <= 0:
        return 0.0
    if n > EXACT_POWER_MAX_PAIRS:
        var = psi - d * d
        z = _normal_quantile(1 - alpha / 2)
        if var <= 0:
            return 1.0 if math.sqrt(n) * d > z * math.sqrt(psi) else 0.0
        return _normal_cdf((math.sqrt(n) * d - z * math.sqrt(psi)) / math.sqrt(var))
    psi = min(psi, 1.0)
    crit = _critical_values(n, float(alpha))
    log_fact = np.concatenate([[0.0], np.cumsum(np.log(np.arange(1, n + 1)))])
    sd = math.sqrt(n * psi * (1 - psi))
    m = np.arange(max(0, math.floor(n * psi - 9 * sd - 1)), min(n, math.ceil(n * psi + 9 * sd + 1)) + 1)
    p_m = np.exp(_log_binom_pmf(np.full_like(m, n), m, psi, log_fact))
    q = max(p10, p01) / (p10 + p01)
    k = np.arange(m.max() + 1)
    mm, kk = np.meshgrid(m, k, indexing="ij")  # [m, k]
    valid = kk <= mm
    pmf = np.where(valid, np.exp(_log_binom_pmf(mm, np.minimum(kk, mm), q, log_fact)), 0.0)
    c = crit[m][:, None]
    reject = valid & (c >= 0) & ((kk <= c) | (kk >= mm - c))
    return float(np.sum(p_m * np.sum(np.where(reject, pmf, 0.0), axis=1)))


@lru_cache(maxsize=4096)
def min_detectable_difference(
    n: int, discordance: float, power: float = 0.8, alpha: float = 0.05
) -> float | None:
    """Smallest paired difference of success rates the exact McNemar test detects with ``power``.

    Method: for a difference ``d`` the discordance is taken as ``psi = max(observed discordance,
    d)`` (a difference ``d`` needs at least ``d`` of the pairs discordant), ``p10 = (psi + d) / 2``,
    ``p01 = (psi - d) / 2``, and the power is :func:`mcnemar_power` (exact up to
    :data:`EXACT_POWER_MAX_PAIRS` pairs, normal approximation above). The smallest ``d`` in (0, 1]
    reaching ``power`` is found by bisection (power grows with ``d``) to 1e-4.

    Args:
        n: Number of paired episodes.
        discordance: Observed fraction of discordant pairs, ``(b + c) / n``.
        power: Target power.
        alpha: Two-sided significance level.

    Returns:
        The difference as a proportion, or None when even ``d = 1`` (every pair discordant the
        same way) is not detected with that power, e.g. with 5 pairs the exact test never rejects
        at 0.05 (its smallest p-value is 2 / 32).
    """
    if n <= 0:
        return None

    def pw(d: float) -> float:
        psi = min(1.0, max(discordance, d))
        return mcnemar_power(n, (psi + d) / 2, (psi - d) / 2, alpha)

    if pw(1.0) < power:
        return None
    lo, hi = 0.0, 1.0
    while hi - lo > 1e-4:
        mid = 0.5 * (lo + hi)
        if pw(mid) >= power:
            hi = mid
        else:
            lo = mid
    return hi

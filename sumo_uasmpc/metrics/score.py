"""nuPlan's closed-loop score: multipliers times a weighted average of the other scores.

score = prod(multipliers) * sum_i(w_i * s_i) / sum_i(w_i), with the weights of nuPlan's
closed-loop challenge (ego progress 5, TTC 5, speed-limit compliance 4, comfort 2) and the
multipliers no at-fault collisions, drivable-area compliance, making progress and
driving-direction compliance. Every input is a score in [0, 1].
"""

from __future__ import annotations

from collections.abc import Mapping

#: Weighted-average terms and their weights.
SCORE_WEIGHTS: dict[str, float] = {
    "ego_progress": 5.0,
    "ttc_within_bound": 5.0,
    "speed_limit_compliance": 4.0,
    "ego_is_comfortable": 2.0,
}
#: Terms that multiply the weighted average (any 0 zeroes the score).
SCORE_MULTIPLIERS: tuple[str, ...] = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "making_progress",
    "driving_direction_compliance",
)


def closed_loop_score(metrics: Mapping[str, float]) -> float:
    """The nuPlan closed-loop score in [0, 1] from a dict of per-metric scores.

    ``metrics`` must hold every key of ``SCORE_WEIGHTS`` and ``SCORE_MULTIPLIERS`` (extra
    keys are ignored); a missing key raises ``KeyError`` naming it, and a value outside
    [0, 1] raises ``ValueError`` (a typo or an unnormalised value must not pass silently).
    """
    needed = (*SCORE_MULTIPLIERS, *SCORE_WEIGHTS)
    missing = [k for k in needed if k not in metrics]
    if missing:
        raise KeyError(f"closed_loop_score: missing metric(s) {missing}")
    for k in needed:
        v = float(metrics[k])
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"closed_loop_score: {k}={v} is not a score in [0, 1]")
    multiplier = 1.0
    for k in SCORE_MULTIPLIERS:
        multiplier *= float(metrics[k])
    weighted = sum(w * float(metrics[k]) for k, w in SCORE_WEIGHTS.items()) / sum(SCORE_WEIGHTS.values())
    return multiplier * weighted

"""What a recorded flight's data say about staying in K: its per-flight statement.

Two figures per audited flight, replayed under ``Omega_k`` (batch k's D(x)):

* **Inside D(x).** The fraction of the validated replay's control periods whose causal
  disturbance estimate lay inside D(x) (its reliability margin at least 0: inside the
  box widened by the estimate's own noise), with a Clopper-Pearson interval on the
  period's effective samples (:func:`~reachaudit.pipeline.conformal.serial_coverage`).

* **A lower bound on the probability of staying in K.** The sampled supervisors keep a
  flight that starts in ``{W >= 0}`` inside K whenever the disturbance stays inside D(x)
  throughout, held over each control period (:mod:`reachaudit.replay.supervisors`). So
  ``P(stay in K) >= P(S <= m)``, with ``S`` the flight's whole-flight score (its largest
  ``|d - mu(x)| / sigma(x)``) and m the table's multiplier, and
  :mod:`reachaudit.pipeline.conformal` bounds the latter from the J flights after batch
  k (the ones batch k did not see), exchangeable with this one:

  - a multiplier fixed beforehand (``--bound fixed``, the paper's m): with ``J'`` of
    the other calibration flights and ``c`` of them inside throughout,
    ``P >= c / (J' + 1)``;
  - the whole-flight multiplier ``S_(q)``, ``q = ceil((1 - alpha)(J + 1))``, calibrated
    on J flights this one is among: its rank among them is uniform, so ``P >= q / J``
    (``q / (J + 1)`` for a flight not among them);
  - a per-sample multiplier bounds a fraction of samples, not a whole flight: no bound.

  *What it assumes*: flights exchangeable (flown under the same conditions, none picked
  after the fact); the disturbance a supervised flight would meet scores as the one met
  as flown (the score is taken along the recorded states); the disturbance held over each
  control period and the kernel exact up to its measured off-grid defect (the sampled
  supervisor's argument). The probability is over the draw of the flights, not a
  property of this flight's fixed history.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import polars as pl

from ..pipeline import conformal


def inside_fraction(trace: pl.DataFrame) -> dict[str, Any] | None:
    """The validated replay's control periods with a measurement (``margin`` finite)
    whose estimate lay inside D(x) (``margin >= 0``), as a coverage with its interval;
    None when nothing was measured."""
    margin = trace["margin"].to_numpy() if "margin" in trace.columns else np.zeros(0)
    margin = margin[np.isfinite(margin)]
    if not len(margin):
        return None
    return conformal.serial_coverage(margin >= 0.0).as_dict()


def probability_in_k(flight_id: str, batch: dict[str, Any] | None) -> tuple[float | None, str]:
    """The lower bound of the module's docstring on the probability that a flight like
    ``flight_id`` stays in K under the batch's table (its learn report; None: the prior
    D0, which has no calibration), and how it was reached (or why there is none)."""
    if batch is None:
        return None, "replayed under the prior D0, which no flight calibrates"
    doc = batch.get("conformal")
    if doc is None:
        return None, "no later flight calibrates its batch"
    ids, S = doc["flights"], np.asarray(doc["whole_flight_scores"], dtype=float)
    J, bound = len(ids), batch.get("bound", "fixed")
    if bound == "whole-flight":
        q = math.ceil(doc["coverage"] * (J + 1) - 1e-9)
        among = flight_id in ids
        p = q / J if among else q / (J + 1)
        among_text = " (this one among them)" if among else ""
        multiplier = doc["whole_flight_multiplier"]
        return min(
            p, 1.0
        ), f"whole-flight multiplier {multiplier:.3g}, calibrated on {J} flights{among_text}"
    if bound == "per-sample":
        return None, "a per-sample multiplier bounds a fraction of samples, not a whole flight"
    m = float(doc["m"])
    others = np.asarray([s for f, s in zip(ids, S, strict=True) if f != flight_id])
    if not len(others):
        return None, "no other later flight calibrates its batch"
    inside = int(np.sum(m >= others))
    return conformal.probability_inside(others, m), (
        f"{inside} of the {len(others)} other later flights stayed inside mu +/- {m:g} sigma "
        "throughout"
    )


def own_score(flight_id: str, batch: dict[str, Any] | None) -> tuple[float, float] | None:
    """The flight's whole-flight score against the batch's table and the table's shared
    multiplier, where the batch was calibrated on it (None otherwise, or when the
    table's channels have multipliers of their own)."""
    doc = None if batch is None else batch.get("conformal")
    if doc is None or flight_id not in doc["flights"]:
        return None
    mults = set((batch or {}).get("multipliers", {}).values())
    if len(mults) != 1:
        return None
    return float(doc["whole_flight_scores"][doc["flights"].index(flight_id)]), mults.pop()


#: What the probability assumes, in one sentence (the report shows it beside the figure).
ASSUMES = (
    "flights exchangeable, the supervised flight meeting the disturbance as flown, held "
    "over each control period"
)


def flight_guarantee(
    flight_id: str, validated: pl.DataFrame | None, batch: dict[str, Any] | None
) -> dict[str, Any]:
    """The flight's statement: ``inside`` (:func:`inside_fraction` of its validated
    replay), ``probability`` and ``how`` (:func:`probability_in_k`), ``assumes`` and one
    ``sentence`` for a reader."""
    inside = None if validated is None else inside_fraction(validated)
    p, how = probability_in_k(flight_id, batch)
    parts, own = [], own_score(flight_id, batch)
    if own is not None:
        score, m = own
        parts.append(f"as flown, its residuals {'stayed inside' if score <= m else 'left'} "
                     f"mu +/- {m:.3g} sigma (largest score {score:.3g})")  # fmt: skip
    if inside is not None:
        parts.append(f"its disturbance estimate stayed inside D(x) in {inside['fraction']:.1%} "
                     f"of the validated replay's control periods (95% interval "
                     f"{inside['low']:.1%} to {inside['high']:.1%})")  # fmt: skip
    if p is None:
        parts.append(f"no probability of staying in K is stated ({how})")
    elif p == 0:
        parts.append(f"the data bound the probability that a flight like it stays in K by "
                     f"nothing above 0 ({how})")  # fmt: skip
    else:
        parts.append(f"a flight like it stays in K under the supervisors with probability at "
                     f"least {p:.2f} ({how}; assuming {ASSUMES})")  # fmt: skip
    sentence = "; ".join(parts)
    return {"inside": inside, "own_score": None if own is None else own[0],
            "probability": None if p is None else round(p, 4), "how": how,
            "assumes": ASSUMES, "sentence": sentence[0].upper() + sentence[1:] + "."}  # fmt: skip

"""Coherence of the cuts: Table II (detected and optimal), and the Fig. 1 and Fig. 3 maps.

* Table II, detected (a Coherent Lightcuts render): for s in 16, 8, 4, 2, the share of the
  total cut (summed over pixels) built while the pixel still belonged to a block of side
  at least s.
* Table II, optimal (a Lightcuts render): for aligned s×s blocks, the share of the total
  cut formed by the refinements common to every pixel of the block (the intersection of
  their refined-node sets is itself a valid cut).
* Fig. 1 map: pixels labelled by their Lightcuts cut, equal cuts equal label.
* Fig. 3 map: per pixel, the share of its cut built before its 2×2 block split (with
  ``min_block`` > 2, which makes no 2×2 block, before its narrowest block split).
"""

from __future__ import annotations

import numpy as np

from .cuts import TABLE2_SIDES


def coherence_statistics(per_point: dict, counters: dict) -> dict:
    """Table II (detected) and the Fig. 3 map from the cut sizes at block splits.

    ``table2_detected[s]``: the share of the total cut (summed over pixels) built while the
    pixel still belonged to a block of side ≥ s (below ``min_block``, that of the narrowest
    side made). ``fig3_share`` (per point): the share of its cut built before its 2×2 block
    split (or its narrowest). Moves ``built_before_split`` out of the maps.
    """
    built = per_point.pop("built_before_split")
    levels = [int(v) for v in counters["levels"]]
    cut = per_point["cut_size"].astype(np.float64)
    total = cut.sum()
    detected = {s: float(built[:, k].sum() / total) if total else 0.0 for k, s in enumerate(levels)}
    k2 = levels.index(2)
    per_point["fig3_share"] = np.where(cut > 0, built[:, k2] / np.maximum(cut, 1), 0.0).astype(np.float32)
    return {"table2_detected": detected, "cubemaps_built": counters["cubemaps_built"],
            "block_memory_bytes": counters["block_memory_bytes"], "blocks_split": counters["blocks_split"]}


def optimal_shares(per_point: dict) -> dict:
    """Table II (optimal) of a Lightcuts render, and its Fig. 1 map.

    ``table2_optimal[s]``: over aligned s×s blocks, the share of the total cut formed by
    the refinements common to every pixel of the block. ``fig1_regions`` (per point):
    labels 1, 2, ... equal where the Lightcuts cuts are identical (0: no gather point). Replaces the raw
    ``common_refinements`` and ``cut_hash`` arrays.
    """
    common = per_point.pop("common_refinements")
    _, labels = np.unique(per_point.pop("cut_hash"), return_inverse=True)
    per_point["fig1_regions"] = labels.astype(np.int32).reshape(-1) + 1  # 0: no gather point
    total = per_point["cut_size"].astype(np.float64).sum()
    return {s: float(common[:, k].sum() / total) if total else 0.0 for k, s in enumerate(TABLE2_SIDES)}


def region_colours(labels: np.ndarray, seed: int = 0) -> np.ndarray:
    """(h, w, 3) float32 display colours of a label map: one random colour per label,
    black for label 0 (no gather point)."""
    labels = np.asarray(labels)
    palette = np.random.default_rng(seed).uniform(0.15, 1.0, (int(labels.max()) + 1, 3)).astype(np.float32)
    palette[0] = 0.0
    return palette[labels]


def table2_markdown(name: str, stats: dict) -> str:
    """Table II for one scene as a markdown table (shares in percent)."""
    sides = [s for s in TABLE2_SIDES]
    optimal, detected = stats.get("table2_optimal", {}), stats.get("table2_detected", {})
    cell = lambda d, s: f"{100 * d[s]:.0f}" if s in d else "–"  # noqa: E731
    head = "| scene | " + " | ".join(f"optimal {s}" for s in sides) + " | " + " | ".join(f"detected {s}" for s in sides) + " |"
    rule = "|---" * (1 + 2 * len(sides)) + "|"
    row = f"| {name} | " + " | ".join(cell(optimal, s) for s in sides) + " | " + " | ".join(cell(detected, s) for s in sides) + " |"
    lines = [head, rule, row]
    narrowest = stats.get("min_block", 1)
    below = [s for s in sides if s < narrowest]
    if detected and below:  # no such block was made: those columns repeat the narrowest made
        lines.append(f"\n(min_block {narrowest}: no block narrower than {narrowest} pixels is made, so detected "
                     f"{', '.join(map(str, below))} is the share built in blocks of {narrowest} or more.)")
    return "\n".join(lines)

"""Checks the capture-benchmark tests share (tests/test_capture_benchmark*.py): a table's rows and keys, predictions
compared without their timings, and the fit's independence from the ground truth."""

import numpy as np

from decafsim.capture.table import TABLE_KEYS
from decafsim.learning.benchmark import ROWS, fit_row

#: Prediction fields that are wall times, not results.
TIMINGS = ("fit_seconds", "network_seconds")
#: Metrics every row of a table has (the rest may be None where undefined, e.g. contacts of ``benchmark``).
ALWAYS = ("pve_mm", "pve_rel_mm", "col_dist_mm", "non_col_pct", "defe_mm", "fit_s_per_frame")


def check_rows(doc: dict, frames: int, rows=ROWS) -> dict:
    """Every row (``rows``, in order) of table.json ``doc`` with every key, ``frames`` frames, the ALWAYS metrics finite
    and >= 0, the others finite or None; returns {row: row dict}."""
    assert [r["row"] for r in doc["rows"]] == list(rows), [r["row"] for r in doc["rows"]]
    for r in doc["rows"]:
        assert tuple(r) == TABLE_KEYS, (r["row"], sorted(r))
        assert r["frames"] == frames, (r["row"], r["frames"], frames)
        for k in ALWAYS:
            assert r[k] is not None and np.isfinite(r[k]) and r[k] >= 0, (r["row"], k, r[k])
        for k in TABLE_KEYS[1:]:
            assert r[k] is None or np.isfinite(r[k]), (r["row"], k, r[k])  # finite where defined
    return {r["row"]: r for r in doc["rows"]}


def prediction_differences(old: dict, new: dict) -> list:
    """The fields (timings aside) in which two predictions differ, NaN equal to NaN, after casting ``new`` to ``old``'s
    dtypes."""
    return [k for k in old if k not in TIMINGS
            and not np.array_equal(np.asarray(new[k], old[k].dtype), old[k], equal_nan=True)]


def check_fit_ignores_ground_truth(ep, out, rows=("ours", "ours_exact_keypoints", "benchmark", "oracle"), **kw):
    """``ep`` (its ground truth corrupted by the caller) fitted again for ``rows`` with :func:`fit_row`'s ``kw``: all
    but ``oracle`` give the stored predictions in ``out`` bitwise, the oracle does not."""
    observed = {}
    for row in rows:
        got = fit_row(ep, row, observed=observed, **kw)
        stored = dict(np.load(out / "predictions" / row / f"ep_{ep.id:06d}.npz"))
        diff = prediction_differences(stored, got)
        if row == "oracle":
            assert diff, "the oracle reads the ground truth: corrupting it must change its fit"
        else:
            assert not diff, f"row {row}: the fit changed when the ground truth was corrupted ({diff})"

"""The capture benchmark's scoring, numpy only: the paper's Sec. 5 metrics (:mod:`.metrics`), the files
the benchmark writes and reads (:mod:`.predictions`), the tables (:mod:`.table`) and Fig. 12 (:mod:`.figures`)."""

from .predictions import (read_ground_truth, read_index, read_prediction, write_ground_truth, write_index,
                          write_prediction)
from .table import rescore, score_directory, write_tables

__all__ = ["write_ground_truth", "write_prediction", "read_ground_truth", "read_prediction", "write_index",
           "read_index", "score_directory", "write_tables", "rescore"]

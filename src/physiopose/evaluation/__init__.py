"""Evaluation against references: the paper's metrics, baselines, statistics and report.

* :mod:`physiopose.evaluation.core`: run every method on each sequence, score, pool, test; ``results.json``.
* :mod:`physiopose.evaluation.runners`: multi-view recordings (leave-one-out reference), reference files and
  TotalCapture (:mod:`physiopose.evaluation.totalcapture` reads its files).
* :mod:`physiopose.evaluation.stats`: Wilcoxon signed-rank tests and Holm–Bonferroni correction.
* :mod:`physiopose.evaluation.report`: Markdown + PNG report.
* :mod:`physiopose.evaluation.cli`: the ``physiopose evaluate`` command.

See ``docs/EVALUATION.md``.
"""

from physiopose.evaluation.core import (
    METHODS,
    Evaluation,
    SequenceInput,
    SequenceScores,
    evaluate_sequences,
    score_sequence,
    summarize,
    write_results,
)
from physiopose.evaluation.runners import evaluate_multiview, evaluate_reference_file, evaluate_totalcapture

__all__ = [
    "METHODS",
    "Evaluation",
    "SequenceInput",
    "SequenceScores",
    "evaluate_multiview",
    "evaluate_reference_file",
    "evaluate_totalcapture",
    "evaluate_sequences",
    "score_sequence",
    "summarize",
    "write_results",
]

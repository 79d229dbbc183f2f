"""Evaluation against references: the paper's metrics, baselines, statistics and report.

* :mod:`physiopose.evaluation.core`: run every method on each sequence, score, pool, test; ``results.json``.
* :mod:`physiopose.evaluation.procedures`: multi-view recordings (leave-one-out reference), reference files and
  TotalCapture (:mod:`physiopose.evaluation.totalcapture` reads its files).
* :mod:`physiopose.evaluation.stats`: Wilcoxon signed-rank tests and Holm–Bonferroni correction.
* :mod:`physiopose.evaluation.report`: Markdown + PNG report.
* :mod:`physiopose.evaluation.cli`: the ``physiopose evaluate`` command.

See ``docs/EVALUATION.md``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from physiopose._exports import lazy_exports

if TYPE_CHECKING:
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
    from physiopose.evaluation.procedures import evaluate_multiview, evaluate_reference_file, evaluate_totalcapture

_CORE = ("METHODS", "Evaluation", "SequenceInput", "SequenceScores", "evaluate_sequences", "score_sequence")
_PUBLIC = {name: "physiopose.evaluation.core" for name in (*_CORE, "summarize", "write_results")} | {
    name: "physiopose.evaluation.procedures"
    for name in ("evaluate_multiview", "evaluate_reference_file", "evaluate_totalcapture")
}
"""Imported on first use (PEP 562): the main CLI imports :mod:`physiopose.evaluation.cli` to register
``physiopose evaluate`` for every command, and the evaluation's SciPy imports took 1.2 s and ~60 MiB there."""


__getattr__, __dir__ = lazy_exports(__name__, globals(), _PUBLIC)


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

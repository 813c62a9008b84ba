"""Evaluation: per-instance pose errors, the paper's tables, BOP19 result files and the iteration curve."""

from kspecpose.evaluation.errors import InstanceErrors, ObjectErrorTables, instance_errors
from kspecpose.evaluation.journal import EstimateJournal, settings_fingerprint
from kspecpose.evaluation.replay import ResultsReplay
from kspecpose.evaluation.report import EvaluationReport, write_bop19_csv, write_report
from kspecpose.evaluation.runner import (
    CascadeEvaluation,
    ImageEstimates,
    estimate_images,
    evaluate_cascade,
    evaluate_noisy_init,
    match_estimates,
    predict_split,
)

__all__ = [
    "CascadeEvaluation",
    "EstimateJournal",
    "EvaluationReport",
    "ImageEstimates",
    "InstanceErrors",
    "ObjectErrorTables",
    "ResultsReplay",
    "estimate_images",
    "evaluate_cascade",
    "evaluate_noisy_init",
    "instance_errors",
    "match_estimates",
    "predict_split",
    "settings_fingerprint",
    "write_bop19_csv",
    "write_report",
]

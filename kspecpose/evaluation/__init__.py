"""Evaluation: per-instance pose errors, the paper's tables, BOP19 result files and the iteration curve."""

from kspecpose.evaluation.errors import InstanceErrors, ObjectErrorTables, instance_errors
from kspecpose.evaluation.report import EvaluationReport, write_bop19_csv, write_report

__all__ = ["EvaluationReport", "InstanceErrors", "ObjectErrorTables", "instance_errors", "write_bop19_csv", "write_report"]

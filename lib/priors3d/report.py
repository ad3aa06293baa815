"""Measured figures: notebooks and pipeline steps record them in one JSON file
(``results/metrics.json`` under ``make reproduce``), from which ``results/REPORT.md`` is rendered."""

from __future__ import annotations

from .io import read_json, write_json

__all__ = ["save_metrics"]


def save_metrics(path, section: str, values: dict) -> None:
    """Merge ``values`` (a JSON-serialisable dict) into ``path`` under ``section``, atomically.

    Notebooks call this at their end when their ``METRICS_PATH`` parameter is set.
    """
    if not isinstance(values, dict):
        raise TypeError(f"values must be a dict, got {type(values).__name__}")
    metrics = read_json(path, default={})
    metrics[section] = values
    write_json(path, metrics)

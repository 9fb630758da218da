"""Evaluation: R2R metrics, the evaluation runner, reports (tables, pictures)."""

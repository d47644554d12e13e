"""Evaluation: the paper's protocol as an API, runners, metrics, plots and videos."""

"""Evaluation of completed clouds: the metrics, reading predictions, the evaluate command."""

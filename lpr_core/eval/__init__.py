"""Evaluation: retrieval (AR@N) and loop-closure (PR, F1max) metrics on plain arrays, and the `lpr eval` runner."""

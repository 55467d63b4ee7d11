"""Evaluation: offline retrieval of the scene encoder (:mod:`workbench.evaluate.retrieval`) with its metrics,
search interface and figures."""

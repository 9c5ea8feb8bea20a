"""Evaluation (SPEC §4): pure metrics (:mod:`model.eval.metrics`), the mean-lighting baseline
(:mod:`model.eval.baselines`) and the one command that writes the JSON (:mod:`model.eval.run`)."""

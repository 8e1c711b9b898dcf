"""Evaluation: one fold's held-out frames (:mod:`fastv2c.eval.evaluate`), the paper's nine-fold
protocol (:mod:`fastv2c.eval.folds`), the metrics (:mod:`fastv2c.eval.metrics`) and the plots
(:mod:`fastv2c.eval.plots`)."""

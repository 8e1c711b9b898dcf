"""Prediction: the pipeline as plain functions (:mod:`fastv2c.runtime.pipeline`), batches through
:class:`~fastv2c.runtime.estimator.HandPoseEstimator`, one frame at a time through
:class:`~fastv2c.runtime.realtime.RealtimeEstimator`, the fast batch predictor
(:mod:`fastv2c.runtime.predictor`) and ONNX export (:mod:`fastv2c.runtime.export`)."""

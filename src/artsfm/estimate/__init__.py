"""Estimators: the paper's method, the OpenCV per-link baseline and their shared pieces."""

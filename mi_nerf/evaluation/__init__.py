"""Scores: image and depth metrics, per-view and per-split scoring, depth-eval (predicted
against ground-truth EXRs), mesh-eval (a mesh against the scene's surface), and plots.
"""

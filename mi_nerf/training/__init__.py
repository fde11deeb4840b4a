"""Training: the optimisation step, the loop and its hooks, the random pixel draws, scene-sized
field settings, checkpoints and run folders.
"""

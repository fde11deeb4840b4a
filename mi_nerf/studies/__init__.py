"""Studies built on training and evaluation: the reference's staged pipeline and ablations, the
experiments, the speed-against-error sweep and the depth and geometry tables. Used by scripts/.
"""

"""Volume rendering: stratified and importance sampling, ray/box culling, the occupancy grid,
compositing (weights, transmittance, colour and depth), packed marching, and whole images.
"""

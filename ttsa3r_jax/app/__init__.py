"""The application side: the ``ttsa3r`` command line, the run job, video input, exports, plots.

These modules import OpenCV, matplotlib and tqdm; ``import ttsa3r_jax`` never imports this package.
"""

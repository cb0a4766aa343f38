"""Benchmarks (``endo3d bench``): accuracy, robustness and speed figures against the issues' targets."""

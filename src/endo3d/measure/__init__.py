"""Measurement: the ruler's 3D profile, distances with uncertainties and refusals, polyp sizing."""

"""The virtual endoscope: analytic scenes, physically based frames, capture sets with ground truth."""

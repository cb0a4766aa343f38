"""Projected patterns on the direction-cosine grid of the projector (see docs/formats.md)."""

from endo3d.patterns.builtin import BUILTIN, builtin_pattern, line_pattern, render_stripes, stripes_pattern
from endo3d.patterns.pattern import Pattern, Stripe

__all__ = ["BUILTIN", "Pattern", "Stripe", "builtin_pattern", "line_pattern", "render_stripes", "stripes_pattern"]

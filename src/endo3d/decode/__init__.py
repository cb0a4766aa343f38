"""Decoding coded stripe patterns: which stripe of the pattern each detected stripe point is."""

from endo3d.decode.stripes import DECODE_REASONS, CodedModel, Decoded, DecodeOptions, decode_stripes

__all__ = ["DECODE_REASONS", "CodedModel", "DecodeOptions", "Decoded", "decode_stripes"]

"""endo3d: 3D and true millimetres for flexible endoscopy with a laser DOE projector and one camera."""

__version__ = "0.1.0"

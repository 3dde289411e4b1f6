"""cmmvision: keep coordinate measuring machines from crashing.

A camera registered to the CMM from images of a standard sphere watches the
workspace; a live 3D model of the cell checks every probe move before the
machine makes it.  This package imports nothing heavy at start-up: import the
sub-packages you need (``cmmvision.camera``, ``cmmvision.calibration`` ...).
"""

__version__ = "0.1.0"

__all__ = ["__version__"]

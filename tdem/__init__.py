"""tdem: Taichi DEM of the NGI-type (VDDCSS) simple shear test."""
__version__ = "0.1.0"

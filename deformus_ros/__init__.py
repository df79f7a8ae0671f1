"""deformus_ros: deformation-aware handheld ultrasound simulation.

Stages (one module each): scene -> scatterers, mesh -> fem (A, offline, cached); backprojection (B);
contact -> deformation (C); imaging (D). pipeline joins them per pose; node and recording are the only
modules that import rclpy.
"""
__version__ = "0.1.0"

"""G-code for GRBL 1.1: parser, interpreter, motion model, dry-run simulator.

The controller side of fabkit: it knows nothing of meshes or parts. See
:mod:`fabkit.gcode.program` for the values that pass between the modules.
"""

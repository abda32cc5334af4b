"""The controller side of fabkit: GRBL 1.1's serial protocol, a virtual GRBL, the streamer.

:mod:`fabkit.control.protocol` parses and formats the lines a GRBL 1.1 controller sends
and holds its real-time command bytes; the virtual controller and the streamer build on
it. This package knows nothing of meshes or parts: it receives finished G-code blocks.
"""

"""t2s: a workbench for multi-sensor (camera, LiDAR, 4D radar) 3D visual grounding.

Implements the Talk2Sensors paper (TSFormer with LRPS and SPMA) and its evaluation; see the
README for the two set-up commands and the module map.
"""
__version__ = "0.1.0"

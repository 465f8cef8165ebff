"""The embedded synthetic tri-sensor grounding benchmark (camera, LiDAR, 4D radar), written in
the real View-of-Delft / Talk2Sensors layout plus sidecars (docs/interfaces.md).

``scene`` (street layouts, objects), ``rays`` (shared ray casting), ``lidar``, ``radar``,
``camera`` (sensor simulators), ``prompts`` (cue taxonomy, meanings, grammar), ``rig``
(VoD's calibration as the template rig) and ``writer`` (``write_root``).
"""
from .writer import SynthSpec, generate_frame, write_root

__all__ = ["SynthSpec", "generate_frame", "write_root"]

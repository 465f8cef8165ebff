"""Evaluation: the VoD protocol, grounding accuracy, KITTI-format I/O."""

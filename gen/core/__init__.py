"""The pure core: numpy/OpenCV/OpenEXR only, importing nothing of procam above it.

Frames and sign conventions (:mod:`gen.core.geometry`), renderer-agnostic specs
(:mod:`gen.core.spec`), projector patterns, the transport compositor, tag and highlight
detection, the camera pipeline, the dataset format and safe I/O. Every other layer
(blender_scenes, the gen pipeline, sim2real, train, eval) builds on it.
"""

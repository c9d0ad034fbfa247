"""procam generation: the pure core (spec, config, geometry, pattern, compositor, camera
pipeline, dataset I/O; numpy/OpenCV only) and the generation pipeline and CLI."""

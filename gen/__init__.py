"""procam generation.

- :mod:`gen.core`: the pure core every layer shares (geometry, specs, patterns, the
  transport compositor, detection, the dataset format, I/O; numpy/OpenCV only).
- :mod:`gen.config`, :mod:`gen.randomize`, :mod:`gen.render`, :mod:`gen.dataset`,
  :mod:`gen.distributed`: the generation pipeline (TOML -> seeded scenes -> Cycles -> dataset).
- :mod:`gen.sim2real`: real captures, their digital twins and the pseudo-real proxy.
- :mod:`gen.commands`: the ``procam`` subcommands of this package.

Layers and their map: docs/design.md, "Layers".
"""

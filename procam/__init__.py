"""The face of procam: the ``procam`` command (``python -m procam``), on the top floor.

It only assembles the commands that gen, gen.sim2real, train and eval define next to their
configs (each package's ``commands`` module), plus ``demo``, which runs all three.
Layers: docs/design.md, "Layers".
"""

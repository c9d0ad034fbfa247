"""Sim-to-real: real captures (import and validation), their digital twins, and the
pseudo-real proxy in the real capture format. The gap's metrics live in :mod:`eval.gap`.
"""

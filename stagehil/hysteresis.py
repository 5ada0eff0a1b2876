"""The public import path of the KP hysteresis API (docs: design contract), for outside code.

It only re-exports :mod:`stagehil.numerics.hysteresis`; stagehil itself imports from there.
"""

from stagehil.numerics.hysteresis import KPModel, KPOperator, identify_lms, identify_nnls, kernel_count

__all__ = ["KPModel", "KPOperator", "identify_lms", "identify_nnls", "kernel_count"]

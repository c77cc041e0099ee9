"""rads_core: the pure numeric core of the RADS control software.

Functions and small objects over numpy arrays and frozen dataclasses; no I/O, no threads,
no globals, no import-time side effects. SI units throughout (m, rad, s).
"""

__version__ = "0.1.0"

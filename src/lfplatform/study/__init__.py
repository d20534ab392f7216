"""Reproduction studies: a set of model variants (rows) trained and tested over seeds, then tabulated.

``definition`` reads a study file, ``runner`` trains and tests its rows (resumable, optionally in the
background), ``report`` turns the finished rows into the paper's tables, calibration plots and dashboard tables.
"""

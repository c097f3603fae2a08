"""The test and evaluation harness: flies the companion against the SITL and judges the landings.

It may import both :mod:`companion` (the product) and :mod:`sitl` (the PX4 stand-in); neither of
them imports it. :mod:`.lockstep` (a companion mission on the in-process SITL over an in-memory
byte pipe), :mod:`.metrics` (the landing figures and their table), :mod:`.demo` (``companion
demo``), :mod:`.campaign` (``companion campaign``, Monte Carlo on Dask), :mod:`.faultproxy` (link
fault injection, lockstep and UDP), :mod:`.cli` (registers the two sub-commands with the
``companion`` CLI through the ``slope_lander.commands`` entry point).
"""

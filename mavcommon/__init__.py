"""What both ends of the link speak: MAVLink 2 framing and codec, message signing, PX4 mode / mask
constants and the ``.params`` file format.

The companion (the product) and the SITL (its test stand-in) both import this package and never
each other, so the stand-in does not share the product's bugs by importing it. Nothing here
imports ``companion``, ``sitl`` or ``harness`` (tests/test_architecture.py checks it).
"""

"""The paper's control law as pure math: no I/O, no clock, no globals.

Frames are the paper's: world W (x north, y west, z up) and body B (x forward towards
propeller 1, y left towards propeller 2, z up). Quaternions are [w, x, y, z] (see rotations).
"""

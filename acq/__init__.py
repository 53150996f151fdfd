"""Acquisition: the camera protocol, the simulated trigger master and cameras, session writers.

The Aravis and Basler backends, the Teensy link and the recorder join with the capture work.
"""

"""Workflows: whole jobs composed of several stages (simulate a recording, the demo).

This is the layer between the CLI and the stages: it may import ``acq``, ``detect``,
``recon`` and ``analysis``; only ``lab.cli`` imports it, and the foundation modules of
``lab`` never do. Workflows take and return typed objects and paths; the CLI prints.
"""

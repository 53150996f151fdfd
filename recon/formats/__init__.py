"""Readers of calibrations and skeleton fits written by other tools (the reference ACM).

They return typed objects (:class:`~recon.camera.CameraSet`,
:class:`~recon.formats.acm.AcmSkeletonFit`) and never touch a session; the CLI writes them
with :mod:`recon.session_io`.
"""

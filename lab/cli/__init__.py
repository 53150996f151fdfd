"""The ``lab`` command line: thin command modules over the library, one per command group.

The CLI owns the console (rich, on stderr for logs and progress), logging setup
and exit codes; the library below it only logs and raises.
"""

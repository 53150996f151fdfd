"""Placeholder while the foundation is assembled; replaced before this issue is resolved."""


def inspect() -> None:
    """Not yet available."""
    raise NotImplementedError

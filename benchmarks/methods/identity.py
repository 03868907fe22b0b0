"""Identity: the zero field, the floor every method must beat."""
from __future__ import annotations

from . import Params, register
from .common import zero_field


class IdentityParams(Params):
    pass


@register("identity", IdentityParams, "the zero field (no registration)", pyramid=False)
def identity(reference, deformed, params: IdentityParams):
    """The zero field on the deformed grid, and an empty info dict."""
    return zero_field(deformed), {}

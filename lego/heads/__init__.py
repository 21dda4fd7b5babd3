"""The heads lego generates or converts: ``tiny`` (the procedural FLAME-layout head of the tests and the
course's live runs). Where each head's shipped files live is ``lego.assets``'s."""

__all__ = []  # the heads are its submodules (lego.heads.tiny)

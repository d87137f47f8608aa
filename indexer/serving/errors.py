"""The errors of enrollment, identification and the catalogue; the service maps each to one HTTP status."""

from __future__ import annotations


class InvalidRequest(ValueError):
    """Bad input to the catalogue, enrollment or identification (the service answers 400); nothing
    was written."""


class NotFound(LookupError):
    """A tree / surface / image id that does not exist (the service answers 404)."""


class UnknownSurface(NotFound):
    """The surface id does not exist."""


class UnknownTree(NotFound):
    """The tree id does not exist."""


class UnknownImage(NotFound):
    """The image id does not exist."""


class AlreadyExists(ValueError):
    """A tree's external_ref or a surface's label is taken (the service answers 409)."""


class MissingSignature(LookupError):
    """An enrolled image has no signature of the served descriptor model, or no stored photo (409)."""


class DuplicateImage(ValueError):
    """These exact bytes are already enrolled on `surface_id` (this surface, or another one when
    duplicates are not allowed); `image_id` is the existing image (409)."""

    def __init__(self, image_id: int, surface_id: int) -> None:
        super().__init__(f"this photo is already enrolled on surface {surface_id} as image {image_id}")
        self.image_id = image_id
        self.surface_id = surface_id


class VersionMismatch(ValueError):
    """A conditional edit whose expected version is not the resource's `version` (412); nothing changed."""

    def __init__(self, version: int) -> None:
        super().__init__(f"the current version is {version}")
        self.version = version


class NotReady(RuntimeError):
    """No vocabulary for the descriptor model yet (run `barkid index vocab` or the demo; 503)."""


class StorageFull(OSError):
    """The data directory's disk is full (ENOSPC/EDQUOT): nothing was saved (the service answers 507)."""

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


class UnusablePhoto(InvalidRequest):
    """A query photo that cannot be identified as taken (too blurred, too dark or bright, too few
    keypoints, too little bark): refused before GV with what was measured, the limit it missed
    and the advice to retake it (the service answers 400). `photo`: its place among the photos
    of the request (0-based)."""

    advice = "Take the photo again."

    def __init__(self, detail: str, *, measured: float, limit: float, photo: int = 0) -> None:
        super().__init__(detail)
        self.measured = float(measured)
        self.limit = float(limit)
        self.photo = int(photo)


class BlurredPhoto(UnusablePhoto):
    advice = "Hold the phone still, tap the bark to focus, and take the photo again."


class DarkPhoto(UnusablePhoto):
    advice = "Find more light or turn on the flash, and take the photo again."


class BrightPhoto(UnusablePhoto):
    advice = "Shade the bark from direct sun or turn off the flash, and take the photo again."


class FewKeypoints(UnusablePhoto):
    advice = "Step closer so that the bark's texture fills the photo, and take the photo again."


class LittleBark(UnusablePhoto):
    advice = "Fill the whole photo with bark (nothing in front of it, no sky or ground), and take it again."

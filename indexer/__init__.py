"""Signatures, vocabulary, matching, store and datasets of barkid.

The OpenCV decode limit must be set before cv2 is imported anywhere, so it is set here, on the
package every image path goes through. 40 megapixels is the service's upload limit; the decoder
gets a little head-room so that the service, not OpenCV, reports the clear error.
"""

import os

MAX_IMAGE_PIXELS = 40_000_000
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(MAX_IMAGE_PIXELS + 1))

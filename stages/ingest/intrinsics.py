"""Published pinhole intrinsics of the TUM RGB-D Freiburg cameras, looked up from a sequence name.

Values (ETH3D/TUM pixel convention, (0,0) at the centre of the top-left pixel) are TUM's calibrated
colour-camera intrinsics. fr1 and fr2 images are distorted (not undistorted in the TUM release): their five
published plumb-bob coefficients go into the frames manifest, and the features stage undistorts.
"""

from __future__ import annotations

import re

TUM_INTRINSICS: dict[int, tuple[float, float, float, float]] = {
    1: (517.306408, 516.469215, 318.643040, 255.313989),
    2: (520.908620, 521.007327, 325.141442, 249.701764),
    3: (535.4, 539.2, 320.1, 247.6),
}
#: OpenCV plumb-bob coefficients (k1, k2, p1, p2, k3) of the colour cameras whose images are distorted.
TUM_DISTORTION: dict[int, tuple[float, float, float, float, float]] = {
    1: (0.262383, -0.953104, -0.005358, 0.002628, 1.163314),
    2: (0.231222, -0.784899, -0.003257, -0.000105, 0.917205),
}

_CAMERA_PATTERN = re.compile(r"(?:^|[^a-z0-9])(?:freiburg|fr)([123])(?![0-9])")


def tum_camera_from_name(name: str) -> int | None:
    """Freiburg camera number (1, 2 or 3) named in a sequence name, or None when none or ambiguous.

    ``rgbd_dataset_freiburg1_rpy`` -> 1, ``tum_fr3_office`` -> 3, ``fr10_x`` -> None.
    """
    found = {int(m) for m in _CAMERA_PATTERN.findall(name.lower())}
    return found.pop() if len(found) == 1 else None

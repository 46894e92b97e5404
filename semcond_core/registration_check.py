"""Registration coverage of an SfM map (issue #16): how many of the dataset's images the reconstruction placed; and
whether any map has enough 3D points per image to localize against.

The view-graph check (:mod:`semcond_core.pair_consistency`) judges a reconstruction by its verified pairs whose
two images are both registered, so a map that placed only a few images can pass it: statue-of-liberty every=6
(session 10) registered 5 of 23 photos and contradicted none of the pairs among them. A build that leaves more
than ``1 − warn_below`` of its images out therefore warns on its own, records the check in ``map.yaml``
(``registration``) and ``map build`` prints it. Maps triangulated from known poses register every image by
construction and are not checked.

A map with a handful of 3D points (the 7-Scenes stairs sample's six mapping frames are two runs of three frames ~1 cm
apart: no baseline, 3 points) builds without error and then localizes nothing; every build with fewer than
``WARN_POINTS_PER_IMAGE`` points per placed image warns (:func:`sparse_map_warning`; the dev maps have 140–400).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

#: below this registered fraction an SfM build warns (the good dev scenes register 100 %; issue #16 asks ≥ 95 %)
WARN_REGISTERED_BELOW = 0.9


#: fewer 3D points than this per placed image and a build warns (dev maps: 143 statue … 245 repeated; PnP needs ≥ 12
#: inliers among the points one view sees)
WARN_POINTS_PER_IMAGE = 20


def sparse_map_warning(num_points: int, num_images: int, per_image: int = WARN_POINTS_PER_IMAGE) -> str | None:
    """The one-line warning for a map too sparse to localize against, else None."""
    if num_images <= 0 or num_points >= per_image * num_images:
        return None
    return (f"SPARSE MAP: {num_points} 3D points for {num_images} images ({num_points / num_images:.1f} an image, "
            f"warning below {per_image}): most views will not localize; map from images with more overlap and "
            f"baseline between them (or more keypoints, --max-keypoints)")


@dataclass(frozen=True)
class RegistrationCheck:
    registered: int
    images: int
    warn_below: float = WARN_REGISTERED_BELOW

    @property
    def fraction(self) -> float:
        return self.registered / self.images if self.images else 0.0

    @property
    def partial(self) -> bool:
        """Fewer images registered than ``warn_below`` of the dataset: the map covers part of it."""
        return self.fraction < self.warn_below

    def to_dict(self) -> dict:
        return {"registered": self.registered, "images": self.images, "fraction": round(self.fraction, 4),
                "warn_below": self.warn_below, "agrees": not self.partial}


def describe_registration(record: Mapping) -> str:
    """One line for ``map build`` from the ``map.yaml`` ``registration`` record."""
    n, k = int(record["images"]), int(record["registered"])
    line = f"registration: {k}/{n} images placed ({100 * float(record['fraction']):.0f} %)"
    if not record.get("agrees", True):
        line += (f" -- below {100 * float(record['warn_below']):.0f} %: THE MAP COVERS ONLY PART OF THE IMAGES and the "
                 f"view-graph check saw only their pairs (add images between the views, or more pairs)")
    return line

"""OpenCV SIFT as a weight-free baseline: 128-d descriptors, RootSIFT by default.

The RGB tensor is converted to 8-bit grey with ``cv2.cvtColor`` on
the CPU; keypoints come back in OpenCV's pixel convention, sorted by detector response (the score).
RootSIFT (Arandjelović & Zisserman 2012): L1-normalise, element-wise square root — the result is
L2-normalised by construction. Without it, descriptors are plainly L2-normalised.
"""
from __future__ import annotations

from typing import Any, ClassVar

import cv2
import numpy as np
import torch

from ..imageio import check_batch, to_gray_uint8
from .base import BaseExtractor, KeypointSet, resolve_max_keypoints


class SiftExtractor(BaseExtractor):
    name: ClassVar[str] = "sift"
    descriptor_dim = 128

    def __init__(self, max_keypoints: int | None = None, root_sift: bool = True,
                 contrast_threshold: float = 0.04, edge_threshold: float = 10.0, top_k: int | None = None):
        super().__init__()
        max_keypoints = resolve_max_keypoints(max_keypoints, top_k)
        self.max_keypoints = int(max_keypoints)
        self.root_sift = bool(root_sift)
        self.contrast_threshold = float(contrast_threshold)
        self.edge_threshold = float(edge_threshold)
        # A dummy buffer so that .to(device) moves "the extractor" and outputs follow it.
        self.register_buffer("_anchor", torch.zeros(0), persistent=False)

    def identity(self) -> dict[str, Any]:
        return {"name": self.name, "max_keypoints": self.max_keypoints, "root_sift": self.root_sift,
                "contrast_threshold": self.contrast_threshold, "edge_threshold": self.edge_threshold,
                "opencv": cv2.__version__}

    def _detect(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sift = cv2.SIFT_create(nfeatures=self.max_keypoints, contrastThreshold=self.contrast_threshold,
                               edgeThreshold=self.edge_threshold)
        kps, desc = sift.detectAndCompute(gray, None)
        if not kps or desc is None:
            return np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, 128), np.float32)
        pts = np.array([k.pt for k in kps], np.float32)
        resp = np.array([k.response for k in kps], np.float32)
        order = np.argsort(-resp, kind="stable")[: self.max_keypoints]
        pts, resp, desc = pts[order], resp[order], desc[order].astype(np.float32)
        if self.root_sift:
            desc = np.sqrt(desc / np.maximum(desc.sum(1, keepdims=True), 1e-12))
        desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
        return pts, resp, desc

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> list[KeypointSet]:
        images = check_batch(images)
        dev = self._anchor.device
        out = []
        for img in images:
            pts, resp, desc = self._detect(to_gray_uint8(img))
            out.append(KeypointSet(torch.from_numpy(pts).to(dev), torch.from_numpy(resp).to(dev),
                                   torch.from_numpy(desc).to(dev)))
        return out

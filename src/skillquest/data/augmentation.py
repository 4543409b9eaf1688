"""Image augmentation of training batches, as the authors train every policy
(config/algo/aug/image.yaml, applied only in training mode):

1. a batch-wise colour jitter: one random brightness / contrast / saturation / hue change
   (each 0.3, torchvision's formulas, random order) for the whole batch, every sample left
   untouched with probability epsilon = 0.1;
2. a random translation: pad 2 px on each side by edge replication and crop back to the
   original size at a random place per sample (shifts of -2 … +2 px, a 4 px range).

kornia gives both with torchvision's semantics (torchvision does not import beside the CPU
build of torch used here). Random draws come from torch's global generator, which the trainer
seeds and checkpoints, so augmented training is deterministic and resumes exactly.
Camera observations are (B, h, C, H, W); the h frames of a sample share its shift.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor


class ImageAugmentation:
    def __init__(
        self,
        camera_keys: Sequence[str],
        jitter: float = 0.3,
        epsilon: float = 0.1,
        translation: int = 4,
    ) -> None:
        import kornia.augmentation as K  # imported only by runs with cameras (1.4 s)

        self.camera_keys = tuple(camera_keys)
        self.epsilon = epsilon
        self.pad = translation // 2
        self.color_jitter = K.ColorJitter(jitter, jitter, jitter, jitter, same_on_batch=True)
        self._random_crop = K.RandomCrop
        self._crops: dict[tuple[int, int], Any] = {}  # one per image size

    def _crop_to(self, height: int, width: int) -> Any:
        if (height, width) not in self._crops:
            self._crops[height, width] = self._random_crop(
                (height, width), padding=self.pad, padding_mode="replicate"
            )
        return self._crops[height, width]

    def images(self, x: Tensor) -> Tensor:
        """(B, h, C, H, W) uint8 or [0, 1] float images → augmented float images in [0, 1]."""
        if x.dtype == torch.uint8:
            x = x.float() / 255.0
        b, h, c, height, width = x.shape
        jittered = self.color_jitter(x.flatten(0, 1)).view_as(x)
        untouched = torch.rand(b, device=x.device) < self.epsilon
        x = torch.where(untouched[:, None, None, None, None], x, jittered)
        if self.pad:
            x = self._crop_to(height, width)(x.reshape(b, h * c, height, width))
        return x.reshape(b, h, c, height, width).clamp(0.0, 1.0)

    def __call__(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        obs = dict(batch["obs"])
        for key in self.camera_keys:
            obs[key] = self.images(obs[key])
        return {**batch, "obs": obs}


def camera_keys(obs_shapes: Mapping[str, tuple[int, ...]]) -> tuple[str, ...]:
    """The observation keys that are images, (C, H, W)."""
    return tuple(k for k, shape in obs_shapes.items() if len(shape) == 3)

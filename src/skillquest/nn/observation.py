"""Observation encoders: ResNet-18's first layers + spatial softmax per camera, an MLP per
low-dimensional key, concatenated per time step and projected to the model width.

The ResNet layers are written here because torchvision's PyPI build does not import beside
the CPU build of torch this project runs on.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class BasicBlock(nn.Module):
    """ResNet-18's residual block: two 3x3 convs with BatchNorm, a projection on the skip
    path when the shape changes."""

    def __init__(self, in_channels: int, out_channels: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.downsample: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: Tensor) -> Tensor:
        h = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(h)) + self.downsample(x))


class ResNetTrunk(nn.Sequential):
    """ResNet-18's stem (7x7 conv, BN, ReLU, max-pool) and its first four residual blocks
    (layer1 and layer2), as in the authors' code: 128 channels at 1/8 resolution."""

    out_channels = 128

    def __init__(self, in_channels: int = 3) -> None:
        super().__init__(
            nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False),
            nn.BatchNorm2d(64),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
            BasicBlock(64, 64, 1),
            BasicBlock(64, 64, 1),
            BasicBlock(64, 128, 2),
            BasicBlock(128, 128, 1),
        )


class SpatialSoftmax(nn.Module):
    """Expected image coordinates of `num_keypoints` learned heat maps (Levine et al. 2016)."""

    def __init__(self, in_channels: int, height: int, width: int, num_keypoints: int) -> None:
        super().__init__()
        # As the authors': the channels are the heat maps when there are as many keypoints.
        self.keypoints: nn.Module = nn.Identity()
        if num_keypoints != in_channels:
            self.keypoints = nn.Conv2d(in_channels, num_keypoints, 1)
        ys, xs = torch.meshgrid(
            torch.linspace(-1, 1, height), torch.linspace(-1, 1, width), indexing="ij"
        )
        self.register_buffer("grid", torch.stack([xs.flatten(), ys.flatten()], -1), False)

    def forward(self, x: Tensor) -> Tensor:
        attention = self.keypoints(x).flatten(2).softmax(-1)  # (B, K, H*W)
        return (attention @ self.grid).flatten(1)  # (B, 2K): x, y per keypoint


class ImageEncoder(nn.Module):
    """One camera: (N, C, H, W) images, uint8 in [0, 255] or float in [0, 1] → (N, out_dim)."""

    def __init__(self, shape: tuple[int, ...], out_dim: int) -> None:
        super().__init__()
        channels, height, width = shape
        self.trunk = ResNetTrunk(channels)
        with torch.no_grad():
            feature_shape = self.trunk(torch.zeros(1, channels, height, width)).shape
        self.spatial_softmax = SpatialSoftmax(
            ResNetTrunk.out_channels, feature_shape[2], feature_shape[3], out_dim // 2
        )
        self.proj = nn.Linear(2 * (out_dim // 2), out_dim)

    def forward(self, images: Tensor) -> Tensor:
        if images.dtype == torch.uint8:
            images = images.float() / 255.0
        return self.proj(self.spatial_softmax(self.trunk(images)))


class Standardize(nn.Module):
    """(x - mean) / std with statistics from the training data, saved with the weights."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def set_stats(self, mean: Tensor, std: Tensor) -> None:
        self.mean.copy_(mean)
        # Constant features (std ~ 0) are only centred.
        self.std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))

    def forward(self, x: Tensor) -> Tensor:
        return (x - self.mean) / self.std


class MLPEncoder(nn.Sequential):
    """One low-dimensional key: `layers` linear layers with ReLU between them."""

    def __init__(self, in_dim: int, out_dim: int, layers: int = 1, hidden: int = 256) -> None:
        sizes = [in_dim] + [hidden] * (layers - 1) + [out_dim]
        modules: list[nn.Module] = []
        for i in range(layers):
            modules.append(nn.Linear(sizes[i], sizes[i + 1]))
            if i < layers - 1:
                modules.append(nn.ReLU())
        super().__init__(*modules)


class ObservationEncoder(nn.Module):
    """A dict of observations, each (B, h, *shape), → (B, h, out_dim).

    Keys with a 3-d shape (C, H, W) are cameras, 1-d shapes are low-dimensional vectors.
    """

    def __init__(
        self,
        shapes: Mapping[str, tuple[int, ...]],
        out_dim: int,
        image_dim: int = 256,
        lowdim_dim: int = 128,
        lowdim_layers: int = 1,
    ) -> None:
        super().__init__()
        if not shapes:
            raise ValueError("the observation encoder needs at least one observation key")
        self.shapes = {k: tuple(v) for k, v in shapes.items()}
        encoders: dict[str, nn.Module] = {}
        width = 0
        for key, shape in self.shapes.items():
            if len(shape) == 3:
                encoders[key] = ImageEncoder(shape, image_dim)
                width += image_dim
            elif len(shape) == 1:
                encoders[key] = nn.Sequential(
                    Standardize(shape[0]), MLPEncoder(shape[0], lowdim_dim, lowdim_layers)
                )
                width += lowdim_dim
            else:
                raise ValueError(
                    f"observation {key!r}: shape {shape} is neither (C, H, W) nor (D,)"
                )
        self.encoders = nn.ModuleDict(encoders)
        self.proj = nn.Linear(width, out_dim)

    def set_stats(self, stats: Mapping[str, Mapping[str, Tensor]]) -> None:
        """Per-key {'mean', 'std'} of the low-dimensional observations."""
        for key, encoder in self.encoders.items():
            if isinstance(encoder, nn.Sequential) and isinstance(encoder[0], Standardize):
                if key not in stats:
                    raise KeyError(f"no statistics for observation {key!r}")
                encoder[0].set_stats(stats[key]["mean"], stats[key]["std"])

    def forward(self, obs: Mapping[str, Tensor]) -> Tensor:
        features = []
        for key, encoder in self.encoders.items():
            if key not in obs:
                raise KeyError(
                    f"observation {key!r} is missing from the batch (it has {sorted(obs)})"
                )
            x = obs[key]
            shape = self.shapes[key]
            if x.ndim != len(shape) + 2 or tuple(x.shape[2:]) != shape:
                raise ValueError(
                    f"observation {key!r}: expected (B, h, {', '.join(map(str, shape))}), "
                    f"got {tuple(x.shape)}"
                )
            b, h = x.shape[:2]
            if x.dtype != torch.uint8:
                x = x.to(self.proj.weight.dtype)
            features.append(encoder(x.flatten(0, 1)).view(b, h, -1))
        return self.proj(torch.cat(features, dim=-1))


class TaskEncoder(nn.Module):
    """Task embedding: a learned vector per task id (`num_tasks`), or a projection of a given
    embedding such as a frozen text encoder's (`input_dim`)."""

    def __init__(self, out_dim: int, num_tasks: int | None, input_dim: int | None) -> None:
        super().__init__()
        if (num_tasks is None) == (input_dim is None):
            raise ValueError("give exactly one of num_tasks (task ids) or task_emb_dim")
        self.num_tasks = num_tasks
        self.embedding = nn.Embedding(num_tasks, out_dim) if num_tasks else None
        self.proj = nn.Linear(input_dim, out_dim) if input_dim else None

    def forward(self, batch: Mapping[str, Tensor]) -> Tensor:
        if self.embedding is not None:
            if "task_id" not in batch:
                raise KeyError("the batch needs 'task_id' (B,) for the learned task embedding")
            task_id = batch["task_id"]
            if task_id.numel() and (
                task_id.min() < 0 or task_id.max() >= self.embedding.num_embeddings
            ):
                raise ValueError(
                    f"task_id {task_id.tolist()} outside [0, {self.embedding.num_embeddings})"
                )
            return self.embedding(task_id)
        assert self.proj is not None
        if "task_emb" not in batch:
            raise KeyError("the batch needs 'task_emb' (B, E) for the task-embedding projection")
        return self.proj(batch["task_emb"])

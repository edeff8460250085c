"""HorizonNet (Sun et al., CVPR 2019): a panorama's room layout as three values per column.

Re-implemented from the paper and the authors' MIT-licensed release (sunset1995/HorizonNet)
so that its published checkpoints (`resnet50_rnn__mp3d.pth`, ...) load with strict key
matching, without torchvision: the module names below are the ones torchvision's ResNet
and the release's decoder give the state dict.

- Encoder: a ResNet (bottleneck blocks; ResNet-50 at the published size) without its
  classifier; the outputs of its four stages (1/4 to 1/32 of the input) are kept.
- Every convolution that pads horizontally pads circularly instead of with zeros (the
  panorama's columns wrap across the seam). The release wraps such a convolution in a
  two-module sequence (padding, convolution), so its weights are named `<conv>.1.weight`;
  `SeamConv2d` keeps that layout.
- Decoder: each stage's features are squeezed to a few rows by four stride-(2, 1)
  convolutions (`GlobalHeightConv`), resized to W/4 columns with the seam wrapped, and
  stacked into one (C, W/4) sequence; a two-layer bidirectional LSTM reads it left to
  right and back, and a linear layer gives 3 x 4 values per step: 4 image columns each.
- Output per image column (W of them): `bon` (2, W), the ceiling-wall and floor-wall
  boundaries as angles below the horizon in radians (ceiling negative, floor positive:
  the release's sign, the opposite of our latitude), and `cor` (1, W), the logit that a
  wall-wall corner stands in that column.

The input is (B, 3, 512, 1024) RGB in [0, 1], the resolution the checkpoints were trained
at; it is normalised with ImageNet's mean and deviation inside the model.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

#: ImageNet normalisation the encoder was trained with (RGB).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: Input size of the published checkpoints (rows, columns).
INPUT_SIZE = (512, 1024)
#: Image columns per step of the sequence model, and the decoder's channel reduction.
STEP_COLS = 4
OUT_SCALE = 8
#: ResNet depth -> blocks per stage (bottleneck ResNets; the published checkpoints are resnet50).
RESNET_BLOCKS = {"resnet50": (3, 4, 6, 3), "resnet101": (3, 4, 23, 3), "resnet152": (3, 8, 36, 3)}
BOTTLENECK_EXPANSION = 4


def seam_pad(x: torch.Tensor, padding: int) -> torch.Tensor:
    """(B, C, H, W) padded by `padding` columns on each side with the opposite side's."""
    return torch.cat([x[..., -padding:], x, x[..., :padding]], dim=3)


class SeamPad(nn.Module):
    def __init__(self, padding: int) -> None:
        super().__init__()
        self.padding = padding

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return seam_pad(x, self.padding)


class SeamConv2d(nn.Sequential):
    """A k x k convolution padded circularly across columns and with zeros across rows;
    its weights sit at index 1, as in the release's checkpoints."""

    def __init__(self, in_c: int, out_c: int, kernel: int, stride: int | tuple[int, int] = 1, bias: bool = True):
        pad = kernel // 2
        super().__init__(SeamPad(pad), nn.Conv2d(in_c, out_c, kernel, stride=stride, padding=(pad, 0), bias=bias))


class Bottleneck(nn.Module):
    """ResNet v1.5 bottleneck (the stride on the 3 x 3 convolution), torchvision's names."""

    def __init__(self, in_c: int, width: int, stride: int) -> None:
        super().__init__()
        out_c = width * BOTTLENECK_EXPANSION
        self.conv1 = nn.Conv2d(in_c, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = SeamConv2d(width, width, 3, stride=stride, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, out_c, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_c)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_c != out_c:
            self.downsample = nn.Sequential(nn.Conv2d(in_c, out_c, 1, stride=stride, bias=False), nn.BatchNorm2d(out_c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        skip = x if self.downsample is None else self.downsample(x)
        return self.relu(y + skip)


class ResNet(nn.Module):
    """The ResNet trunk (no pooling head, no classifier) with torchvision's module names.
    width: channels of the first stage's bottleneck (64 at the published size)."""

    def __init__(self, blocks: tuple[int, ...], width: int = 64) -> None:
        super().__init__()
        self.conv1 = SeamConv2d(3, width, 7, stride=2, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        # Max pooling pads with -inf on every side in the release too (only convolutions wrap).
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        in_c = width
        for k, n in enumerate(blocks):
            w = width * 2**k
            stage = []
            for i in range(n):
                stage.append(Bottleneck(in_c, w, 2 if (i == 0 and k > 0) else 1))
                in_c = w * BOTTLENECK_EXPANSION
            setattr(self, f"layer{k + 1}", nn.Sequential(*stage))
        self.channels = tuple(width * 2**k * BOTTLENECK_EXPANSION for k in range(len(blocks)))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        features = []
        for k in range(4):
            x = getattr(self, f"layer{k + 1}")(x)
            features.append(x)
        return features


class Encoder(nn.Module):
    """The release's wrapper (`feature_extractor`), whose ResNet is named `encoder`."""

    def __init__(self, blocks: tuple[int, ...], width: int) -> None:
        super().__init__()
        self.encoder = ResNet(blocks, width)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        features: list[torch.Tensor] = self.encoder(x)
        return features


class ConvCompressH(nn.Module):
    """Halves the rows: a 3 x 3 stride-(2, 1) convolution, batch norm, ReLU."""

    def __init__(self, in_c: int, out_c: int) -> None:
        super().__init__()
        self.layers = nn.Sequential(SeamConv2d(in_c, out_c, 3, stride=(2, 1)), nn.BatchNorm2d(out_c), nn.ReLU(True))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.layers(x)
        return out


class GlobalHeightConv(nn.Module):
    """Four row-halving convolutions (c -> c/2 -> c/2 -> c/4 -> out_c), then the columns
    resized to `out_w` with one wrapped column on either side, so the resize blends across
    the seam as the image does."""

    def __init__(self, in_c: int, out_c: int) -> None:
        super().__init__()
        self.layer = nn.Sequential(
            ConvCompressH(in_c, in_c // 2),
            ConvCompressH(in_c // 2, in_c // 2),
            ConvCompressH(in_c // 2, in_c // 4),
            ConvCompressH(in_c // 4, out_c),
        )

    def forward(self, x: torch.Tensor, out_w: int) -> torch.Tensor:
        x = self.layer(x)
        factor = out_w // x.shape[3]
        x = seam_pad(x, 1)
        x = F.interpolate(x, size=(x.shape[2], out_w + 2 * factor), mode="bilinear", align_corners=False)
        return x[..., factor:-factor]


class GlobalHeightStage(nn.Module):
    """The four encoder stages squeezed and stacked into one (B, C, out_w) sequence."""

    def __init__(self, channels: tuple[int, ...]) -> None:
        super().__init__()
        self.ghc_lst = nn.ModuleList([GlobalHeightConv(c, c // OUT_SCALE) for c in channels])

    def forward(self, features: list[torch.Tensor], out_w: int) -> torch.Tensor:
        b = features[0].shape[0]
        return torch.cat([f(x, out_w).reshape(b, -1, out_w) for f, x in zip(self.ghc_lst, features)], dim=1)


class HorizonNet(nn.Module):
    """HorizonNet (module docstring). The keyword arguments are the checkpoint's `kwargs`:
    the release saves `backbone` and `use_rnn`; `width`, `blocks` and `rnn_hidden` (the
    published 64, the backbone's blocks and 512 by default) make the small models of the
    tests. Only the sequence-model variant (`use_rnn=True`) of bottleneck ResNets, the
    published one, is built."""

    x_mean: torch.Tensor
    x_std: torch.Tensor

    def __init__(
        self,
        backbone: str = "resnet50",
        use_rnn: bool = True,
        *,
        width: int = 64,
        blocks: tuple[int, ...] | list[int] | None = None,
        rnn_hidden: int = 512,
    ) -> None:
        super().__init__()
        if backbone not in RESNET_BLOCKS:
            raise ValueError(f"backbone {backbone!r} is not built here; one of {', '.join(RESNET_BLOCKS)}")
        if not use_rnn:
            raise ValueError("only the LSTM variant (use_rnn=True) of HorizonNet is built here")
        blocks = tuple(blocks or RESNET_BLOCKS[backbone])
        if len(blocks) != 4:
            raise ValueError(f"blocks must give the four ResNet stages, got {blocks}")
        self.feature_extractor = Encoder(blocks, width)
        channels = self.feature_extractor.encoder.channels
        self.reduce_height_module = GlobalHeightStage(channels)
        # Rows left per stage at 512 input rows: the stage's rows (512/4 ... 512/32) over 16.
        rows = [INPUT_SIZE[0] // (4 * 2**k) // 16 for k in range(4)]
        c_last = sum(c // OUT_SCALE * max(r, 1) for c, r in zip(channels, rows))
        self.bi_rnn = nn.LSTM(c_last, rnn_hidden, num_layers=2, dropout=0.5, bidirectional=True)
        self.drop_out = nn.Dropout(0.5)
        self.linear = nn.Linear(2 * rnn_hidden, 3 * STEP_COLS)
        # Not in the checkpoints (constants of the encoder's training): non-persistent buffers.
        self.register_buffer("x_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("x_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, 512, 1024) RGB in [0, 1] -> bon (B, 2, 1024), cor (B, 1, 1024)."""
        if tuple(x.shape[2:]) != INPUT_SIZE:
            raise ValueError(f"HorizonNet takes (B, 3, {INPUT_SIZE[0]}, {INPUT_SIZE[1]}) images, got {tuple(x.shape)}")
        x = (x - self.x_mean) / self.x_std
        feature = self.reduce_height_module(self.feature_extractor(x), x.shape[3] // STEP_COLS)
        out, _ = self.bi_rnn(feature.permute(2, 0, 1))  # (steps, B, 2 * hidden)
        out = self.linear(self.drop_out(out))  # (steps, B, 3 * STEP_COLS)
        steps, b = out.shape[:2]
        # Step s, slot k is image column s * STEP_COLS + k.
        out = out.view(steps, b, 3, STEP_COLS).permute(1, 2, 0, 3).reshape(b, 3, steps * STEP_COLS)
        return out[:, 1:], out[:, :1]

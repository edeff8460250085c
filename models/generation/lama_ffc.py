"""Big-LaMa's generator, written here so the official checkpoint (`big-lama/models/best.ckpt`,
a PyTorch Lightning file) loads with ``strict=True`` without LaMa's training code.

The architecture is LaMa's `FFCResNetGenerator` (Suvorov et al. 2022; advimman/lama,
`saicinpainting/training/modules/ffc.py`) with the generator section of its
`configs/training/big-lama.yaml`: input RGB x (1 - mask) and the mask (4 channels);
a reflection-padded 7 x 7 fast Fourier convolution (FFC) to `ngf` = 64 channels;
`n_downsampling` = 3 stride-2 FFCs doubling the channels (the last one splits its output
into a local and a global part, `ratio_gout` = the blocks' ratio 0.75); `n_blocks` = 18
residual blocks of two 3 x 3 FFCs each; the two parts concatenated; 3 transposed
convolutions back up; a reflection-padded 7 x 7 convolution to RGB and a sigmoid.

An FFC has a local part (ordinary convolutions, reflect padding) and a global part whose
global-to-global path is a spectral transform: 1 x 1 conv, BatchNorm, ReLU, then a Fourier
unit (real FFT over the image, real and imaginary parts as channels, 1 x 1 conv,
BatchNorm, ReLU, inverse FFT), added to its input, and a 1 x 1 conv. Paths with no
channels are absent (they have no weights in the checkpoint either).

Module attribute names are the checkpoint's: ``generator.model.<i>.ffc.convl2l.weight``,
``...bn_l``, ``...convg2g.conv1.0``, ``...convg2g.fu.conv_layer``, ``...conv2`` and so on
(`Inpainter.state_dict()` keys equal the checkpoint's `generator.*` keys). Only what
Big-LaMa uses is built: no local Fourier unit (`enable_lfu`), gates, spatial transforms,
squeeze-excitation or output FFC; a config asking for them is refused.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from pipeline.errors import Pano3DError


@dataclass(frozen=True)
class LamaConfig:
    """The generator settings of a LaMa config (defaults: Big-LaMa's)."""

    input_nc: int = 4
    output_nc: int = 3
    ngf: int = 64
    n_downsampling: int = 3
    n_blocks: int = 18
    max_features: int = 1024
    init_ratio_gin: float = 0.0
    init_ratio_gout: float = 0.0
    down_ratio_gin: float = 0.0
    down_ratio_gout: float = 0.0
    block_ratio: float = 0.75

    @classmethod
    def from_yaml(cls, path: Path) -> LamaConfig:
        """The `generator` section of LaMa's config.yaml (its ``${generator.a.b}``
        references resolved); a generator this module does not build is a Pano3DError."""
        import yaml

        try:
            return cls._from_section(path, yaml.safe_load(path.read_text())["generator"])
        except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError, AttributeError) as exc:
            raise Pano3DError(
                f"{path} is not a LaMa config with a readable generator section ({type(exc).__name__}: {exc})"
            ) from None

    @classmethod
    def _from_section(cls, path: Path, gen: dict[str, Any]) -> LamaConfig:

        def value(v: Any) -> Any:
            while isinstance(v, str) and (m := re.fullmatch(r"\$\{generator\.([\w.]+)\}", v)):
                v = gen
                for part in m.group(1).split("."):
                    v = v[part]
            return v

        def kw(section: str) -> dict[str, Any]:
            return {k: value(v) for k, v in (gen.get(section) or {}).items()}

        if gen.get("kind") != "ffc_resnet":
            raise Pano3DError(f"{path}: generator kind {gen.get('kind')!r}; only LaMa's ffc_resnet is supported")
        init, down, block = kw("init_conv_kwargs"), kw("downsample_conv_kwargs"), kw("resnet_conv_kwargs")
        unsupported = [
            f"{k}={v}"
            for k, v in [*init.items(), *down.items(), *block.items()]
            if k not in ("ratio_gin", "ratio_gout", "enable_lfu") or (k == "enable_lfu" and v)
        ]
        for key in ("spatial_transform_layers", "out_ffc"):
            if gen.get(key):
                unsupported.append(f"{key}={gen[key]}")
        if value(gen.get("add_out_act", "sigmoid")) != "sigmoid":
            unsupported.append(f"add_out_act={gen.get('add_out_act')}")
        if block.get("ratio_gin", 0) != block.get("ratio_gout", block.get("ratio_gin", 0)):
            unsupported.append("resnet ratio_gin != ratio_gout")
        ratios = [v for d in (init, down, block) for k, v in d.items() if k.startswith("ratio")]
        unsupported += [f"ratio {r} (a part with no local channels)" for r in ratios if not 0 <= float(r) < 1]
        if unsupported:
            raise Pano3DError(f"{path}: this LaMa generator uses {', '.join(unsupported)}, which is not built here")
        sizes = ("input_nc", "output_nc", "ngf", "n_downsampling", "n_blocks", "max_features")
        return cls(
            **{k: int(value(gen[k])) for k in sizes if k in gen},
            init_ratio_gin=float(init.get("ratio_gin", 0)),
            init_ratio_gout=float(init.get("ratio_gout", 0)),
            down_ratio_gin=float(down.get("ratio_gin", 0)),
            down_ratio_gout=float(down.get("ratio_gout", 0)),
            block_ratio=float(block.get("ratio_gin", 0)),
        )


Parts = tuple[torch.Tensor, torch.Tensor | None]  # (local, global or None)


class FourierUnit(nn.Module):
    """A 1 x 1 conv, BatchNorm and ReLU applied to the image's 2-D real FFT (orthonormal)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv_layer = nn.Conv2d(2 * channels, 2 * channels, 1, bias=False)
        self.bn = nn.BatchNorm2d(2 * channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, h, w = x.shape
        spectrum = torch.fft.rfftn(x, dim=(-2, -1), norm="ortho")
        # Channel 2k is channel k's real part, 2k + 1 its imaginary part (LaMa's order).
        z = torch.stack((spectrum.real, spectrum.imag), dim=2).reshape(n, 2 * c, h, -1)
        z = torch.relu(self.bn(self.conv_layer(z)))
        z = z.reshape(n, c, 2, h, -1)
        return torch.fft.irfftn(torch.complex(z[:, :, 0], z[:, :, 1]), s=(h, w), dim=(-2, -1), norm="ortho")


class SpectralTransform(nn.Module):
    """The global-to-global path of an FFC (module docstring)."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.stride = stride
        self.conv1 = nn.Sequential(
            nn.Conv2d(cin, cout // 2, 1, bias=False), nn.BatchNorm2d(cout // 2), nn.ReLU(inplace=True)
        )
        self.fu = FourierUnit(cout // 2)
        self.conv2 = nn.Conv2d(cout // 2, cout, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.stride == 2:
            x = nn.functional.avg_pool2d(x, 2)
        x = self.conv1(x)
        return self.conv2(x + self.fu(x))


def _split(channels: int, ratio: float) -> tuple[int, int]:
    """(local, global) channel counts, as LaMa rounds them."""
    g = int(channels * ratio)
    return channels - g, g


class FFC(nn.Module):
    """A fast Fourier convolution: local-to-local, local-to-global and global-to-local
    convolutions and the global-to-global spectral transform; absent where a side has
    no channels."""

    def __init__(
        self, cin: int, cout: int, kernel: int, ratio_gin: float, ratio_gout: float, stride: int, padding: int
    ) -> None:
        super().__init__()
        in_l, in_g = _split(cin, ratio_gin)
        out_l, out_g = _split(cout, ratio_gout)

        def conv(a: int, b: int) -> nn.Conv2d | None:
            if not a or not b:
                return None
            return nn.Conv2d(a, b, kernel, stride, padding, bias=False, padding_mode="reflect")

        self.convl2l, self.convl2g, self.convg2l = conv(in_l, out_l), conv(in_l, out_g), conv(in_g, out_l)
        self.convg2g = SpectralTransform(in_g, out_g, stride) if in_g and out_g else None

    def forward(self, x: Parts) -> Parts:
        x_l, x_g = x

        def total(paths: list[tuple[nn.Module | None, torch.Tensor | None]]) -> torch.Tensor | None:
            outs = [m(t) for m, t in paths if m is not None and t is not None]
            return None if not outs else outs[0] if len(outs) == 1 else outs[0] + outs[1]

        out_l = total([(self.convl2l, x_l), (self.convg2l, x_g)])
        assert out_l is not None  # every FFC built here has local input and output channels
        return out_l, total([(self.convl2g, x_l), (self.convg2g, x_g)])


class FFCNormAct(nn.Module):
    """An FFC, then BatchNorm and ReLU on each part it outputs (LaMa's FFC_BN_ACT)."""

    def __init__(
        self, cin: int, cout: int, kernel: int, ratio_gin: float, ratio_gout: float, stride: int = 1, padding: int = 0
    ) -> None:
        super().__init__()
        self.ffc = FFC(cin, cout, kernel, ratio_gin, ratio_gout, stride, padding)
        out_l, out_g = _split(cout, ratio_gout)
        self.bn_l = nn.BatchNorm2d(out_l)
        self.bn_g = nn.BatchNorm2d(out_g) if out_g else None

    def forward(self, x: torch.Tensor | Parts) -> Parts:
        x_l, x_g = self.ffc(x if isinstance(x, tuple) else (x, None))
        x_l = torch.relu(self.bn_l(x_l))
        if self.bn_g is not None and x_g is not None:
            x_g = torch.relu(self.bn_g(x_g))
        return x_l, x_g


class FFCResBlock(nn.Module):
    """Two 3 x 3 FFCs with an identity shortcut on both parts."""

    def __init__(self, channels: int, ratio: float) -> None:
        super().__init__()
        self.conv1 = FFCNormAct(channels, channels, 3, ratio, ratio, padding=1)
        self.conv2 = FFCNormAct(channels, channels, 3, ratio, ratio, padding=1)

    def forward(self, x: Parts) -> Parts:
        y_l, y_g = self.conv2(self.conv1(x))
        return x[0] + y_l, (None if x[1] is None or y_g is None else x[1] + y_g)


class Concat(nn.Module):
    """The local and global parts as one tensor (local channels first)."""

    def forward(self, x: Parts) -> torch.Tensor:
        return x[0] if x[1] is None else torch.cat([x[0], x[1]], dim=1)


class Generator(nn.Module):
    """LaMa's FFCResNetGenerator for `config` (module docstring); `model` is an
    nn.Sequential indexed as in the checkpoint."""

    def __init__(self, config: LamaConfig) -> None:
        super().__init__()
        c = config

        def width(k: int) -> int:
            return min(c.max_features, c.ngf * 2**k)

        layers: list[nn.Module] = [
            nn.ReflectionPad2d(3),
            FFCNormAct(c.input_nc, c.ngf, 7, c.init_ratio_gin, c.init_ratio_gout),
        ]
        for i in range(c.n_downsampling):
            gout = c.block_ratio if i == c.n_downsampling - 1 else c.down_ratio_gout
            layers.append(FFCNormAct(width(i), width(i + 1), 3, c.down_ratio_gin, gout, stride=2, padding=1))
        layers += [FFCResBlock(width(c.n_downsampling), c.block_ratio) for _ in range(c.n_blocks)]
        layers.append(Concat())
        for i in range(c.n_downsampling, 0, -1):
            up = nn.ConvTranspose2d(width(i), width(i - 1), 3, stride=2, padding=1, output_padding=1)
            layers += [up, nn.BatchNorm2d(width(i - 1)), nn.ReLU(inplace=True)]
        layers += [nn.ReflectionPad2d(3), nn.Conv2d(c.ngf, c.output_nc, 7), nn.Sigmoid()]
        self.model = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.model(x)
        return out


class Inpainter(nn.Module):
    """``model(image, mask)`` as the TorchScript big-lama.pt: image (n, 3, h, w) in [0, 1],
    mask (n, 1, h, w) with 1 where to fill (h, w multiples of 2 ** n_downsampling);
    returns the image with the generator's prediction inside the mask (LaMa's
    `inpainted` output)."""

    def __init__(self, config: LamaConfig) -> None:
        super().__init__()
        self.generator = Generator(config)

    def forward(self, image: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        known = 1.0 - mask
        predicted = self.generator(torch.cat([image * known, mask], dim=1))
        return mask * predicted + known * image


def load_checkpoint(path: Path, config: LamaConfig, on: torch.device) -> Inpainter:
    """The Inpainter of `config` with the `generator.*` weights of the Lightning
    checkpoint at `path` (its 'state_dict'), strictly: a missing, unexpected or
    misshapen weight is a Pano3DError naming it."""
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
        state = checkpoint["state_dict"]
    except Exception as exc:  # not a torch file, pickled objects beyond tensors, no state_dict
        raise Pano3DError(
            f"{path} does not read as a Lightning checkpoint with a state_dict of tensors ({type(exc).__name__}: {exc})"
        ) from None
    generator = {k: v for k, v in state.items() if k.startswith("generator.")}
    model = Inpainter(config)
    try:
        model.load_state_dict(generator, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[:3]
        raise Pano3DError(
            f"{path}'s generator weights do not fit the LaMa generator of its config "
            f"({len(generator)} generator.* tensors): {' '.join(first)}"
        ) from None
    return model.to(on).eval()

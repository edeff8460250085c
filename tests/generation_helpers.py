"""Tiny random-initialised `diffusers` text-to-image pipeline of the classes
`text.backend=diffusion` loads (UNet2DConditionModel, AutoencoderKL, CLIPTextModel and a
CLIP tokenizer over a character vocabulary written here), saved with `save_pretrained`
where the backend looks for it. Its panoramas are noise; loading and inference run the
production code in about a second."""

from __future__ import annotations

import json
import string
from pathlib import Path


def _save_tokenizer(folder: Path) -> None:
    import transformers as T

    specials = ["<|startoftext|>", "<|endoftext|>"]
    chars = string.ascii_lowercase + string.digits + ".,:;!?'-"
    vocab = {t: i for i, t in enumerate(specials + [c for c in chars] + [c + "</w>" for c in chars])}
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    T.CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"), model_max_length=16).save_pretrained(folder)


def save_panorama_diffusion(folder: Path, seed: int = 0) -> Path:
    """A StableDiffusionPipeline with 8-channel blocks saved in `folder` (latent 1/4 of the image)."""
    import diffusers as D
    import torch
    import transformers as T

    torch.manual_seed(seed)
    unet = D.UNet2DConditionModel(
        sample_size=16,
        in_channels=4,
        out_channels=4,
        down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
        block_out_channels=(8, 16),
        layers_per_block=1,
        cross_attention_dim=16,
        attention_head_dim=2,
        norm_num_groups=4,
    )
    vae = D.AutoencoderKL(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * 3,
        up_block_types=("UpDecoderBlock2D",) * 3,
        block_out_channels=(8, 8, 8),
        latent_channels=4,
        norm_num_groups=4,
        layers_per_block=1,
    )
    text = T.CLIPTextModel(
        T.CLIPTextConfig(
            vocab_size=100,
            hidden_size=16,
            intermediate_size=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            max_position_embeddings=16,
            bos_token_id=0,
            eos_token_id=1,
            pad_token_id=1,
        )
    )
    _save_tokenizer(folder / "tokenizer")
    pipe = D.StableDiffusionPipeline(
        unet=unet,
        vae=vae,
        text_encoder=text,
        tokenizer=T.CLIPTokenizer.from_pretrained(folder / "tokenizer"),
        scheduler=D.DDIMScheduler(clip_sample=False, steps_offset=1),
        safety_checker=None,
        feature_extractor=None,
        requires_safety_checker=False,
    )
    pipe.save_pretrained(folder)
    return folder

"""Tiny random-initialised models of the classes the learned backends load, saved with
`save_pretrained` where the backends look for them (a test's $PANO3D_MODELS_DIR).

Same classes as the published checkpoints, small configs: loading and inference run the
production code on them in about a second. The Grounding DINO tokenizer is a BERT
WordPiece tokenizer over a small vocabulary written here (the labels' words).
"""

from __future__ import annotations

from pathlib import Path

#: Words of the tiny tokenizer's vocabulary (besides BERT's special tokens): every word
#: of the size priors' labels, so each label has tokens, plus "." (the label separator).
SPECIAL = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"]


def _vocab() -> list[str]:
    from pipeline.priors.sizes import TABLE

    words = sorted({w for label in TABLE for w in label.split()} | {"piano"})
    return SPECIAL + ["."] + words


def save_grounding_dino(folder: Path, seed: int = 0) -> Path:
    import torch
    import transformers as T

    torch.manual_seed(seed)
    backbone = T.SwinConfig(
        embed_dim=8,
        depths=[1, 1, 1, 1],
        num_heads=[1, 1, 1, 1],
        window_size=4,
        image_size=128,
        out_features=["stage2", "stage3", "stage4"],
    )
    vocab = _vocab()
    text = {
        "model_type": "bert",
        "vocab_size": len(vocab),
        "hidden_size": 16,
        "num_hidden_layers": 1,
        "num_attention_heads": 2,
        "intermediate_size": 32,
        "max_position_embeddings": 256,
    }
    config = T.GroundingDinoConfig(
        backbone_config=backbone,
        text_config=text,
        num_queries=30,
        encoder_layers=1,
        decoder_layers=2,  # transformers ties the box heads of layers 1.. to layer 0: it needs two
        encoder_ffn_dim=32,
        decoder_ffn_dim=32,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        d_model=32,  # the input projections' GroupNorm has 32 groups
        encoder_n_points=2,
        decoder_n_points=2,
        max_text_len=256,
    )
    model = T.GroundingDinoForObjectDetection(config)
    folder.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(folder)
    (folder / "vocab.txt").write_text("\n".join(vocab) + "\n")
    T.BertTokenizer(vocab=str(folder / "vocab.txt")).save_pretrained(folder)
    return folder


def save_sam(folder: Path, seed: int = 0) -> Path:
    import torch
    import transformers as T

    torch.manual_seed(seed)
    vision = T.SamVisionConfig(
        hidden_size=16,
        output_channels=16,
        num_hidden_layers=1,
        num_attention_heads=2,
        image_size=64,
        patch_size=8,
        window_size=4,
        global_attn_indexes=[0],
        mlp_dim=32,
        num_pos_feats=8,
    )
    prompt = T.SamPromptEncoderConfig(hidden_size=16, image_size=64, patch_size=8, mask_input_channels=4)
    decoder = T.SamMaskDecoderConfig(
        hidden_size=16, mlp_dim=32, num_hidden_layers=1, num_attention_heads=2, iou_head_hidden_dim=16
    )
    model = T.SamModel(T.SamConfig(vision_config=vision, prompt_encoder_config=prompt, mask_decoder_config=decoder))
    model.save_pretrained(folder)
    return folder


def save_depth_anything(folder: Path, seed: int = 0) -> Path:
    import torch
    import transformers as T

    torch.manual_seed(seed)
    backbone = T.Dinov2Config(
        hidden_size=16,
        num_hidden_layers=4,
        num_attention_heads=2,
        intermediate_size=32,
        image_size=56,
        patch_size=14,
        out_features=["stage1", "stage2", "stage3", "stage4"],
        reshape_hidden_states=False,
    )
    config = T.DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=16,
        neck_hidden_sizes=[8, 8, 16, 16],
        fusion_hidden_size=8,
        head_hidden_size=8,
        depth_estimation_type="metric",
        max_depth=20,
    )
    T.DepthAnythingForDepthEstimation(config).save_pretrained(folder)
    return folder


def save_perception_models(models_dir: Path) -> Path:
    """The tiny Grounding DINO, SAM and Depth Anything in the folders the learned backends expect."""
    from pipeline.backends import DEPTH_ANYTHING, GROUNDING_DINO, SAM

    save_grounding_dino(models_dir / GROUNDING_DINO.path)
    save_sam(models_dir / SAM.path)
    save_depth_anything(models_dir / DEPTH_ANYTHING.path)
    return models_dir

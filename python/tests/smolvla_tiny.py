"""A SmolVLA that LeRobot builds here without the Hub: LeRobot's own `SmolVLAPolicy` at random
initialisation (`load_vlm_weights=False`), its VLM (`vlm_model_name`) a local folder written by
`write_vlm` with transformers' own classes: a SmolVLMConfig (SmolVLM2's architecture: a
SigLIP-style vision encoder, the pixel-shuffle connector, a Llama text model) at a small size, a
WordLevel tokenizer with SmolVLM's special tokens, and SmolVLM's processor. SmolVLA's own
configuration (`SmolVLAConfig`) keeps LeRobot's defaults but the sizes named in `config`.

Sizes (SmolVLA's real ones in brackets, SmolVLM2-500M-Video-Instruct):
- vision: 32 wide [768], 2 layers [12], 2 heads [12], images 64 x 64 [512], patch 8 [16]: an
  8 x 8 patch grid [32 x 32], pixel shuffle 2 [4]: 16 tokens a camera, a 4 x 4 grid [64, 8 x 8];
- text (Llama): 64 wide [960], 4 layers used [16 of 32], 4 heads [15], 2 key/value heads [5],
  head_dim 16 [64]; the action expert 0.75 of its width (48 [720]), one layer per VLM layer,
  self-attention every 2nd layer, cross-attention between (LeRobot's defaults);
- language: `tokenizer_max_length` 12 [48]; chunk 10 [50]; 10 flow steps [10].
"""

from __future__ import annotations

import os
from typing import Any, Dict, Optional

import torch

SPECIAL = ["<unk>", "<pad>", "<|im_start|>", "<end_of_utterance>", "<fake_token_around_image>", "<image>",
           "<global-img>"]
WORDS = ("push the block to the target pick up put a bowl on plate open drawer top of cabinet and "
         "black in basket alphabet soup place it").split()
IMAGE = 64
PATCH = 8
SCALE = 2
GRID = IMAGE // PATCH // SCALE


def vocab() -> Dict[str, int]:
    toks = SPECIAL + sorted(set(WORDS)) + [f"<row_{r}_col_{c}>" for r in range(1, 7) for c in range(1, 7)]
    return {t: i for i, t in enumerate(toks)}


def write_vlm(path: str, vision: Optional[Dict[str, Any]] = None, text: Optional[Dict[str, Any]] = None) -> str:
    """The VLM folder `SmolVLAConfig.vlm_model_name` names: config.json, the tokenizer and the
    processor, by transformers' own save_pretrained (no weights: SmolVLA builds the VLM from the
    config at random initialisation). `vision`, `text`: other sizes than the ones above (the
    timing script's)."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import (PreTrainedTokenizerFast, SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor,
                              SmolVLMVideoProcessor)

    if os.path.exists(os.path.join(path, "config.json")):
        return path
    v = vocab()
    tok = Tokenizer(models.WordLevel(v, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok, unk_token="<unk>", pad_token="<pad>", bos_token="<|im_start|>",
        eos_token="<end_of_utterance>",
        extra_special_tokens={"fake_image_token": "<fake_token_around_image>", "image_token": "<image>",
                              "global_image_token": "<global-img>", "end_of_utterance_token": "<end_of_utterance>"})
    fast.add_special_tokens({"additional_special_tokens": SPECIAL[2:]})
    ip = SmolVLMImageProcessor(do_resize=False, do_image_splitting=False, max_image_size={"longest_edge": IMAGE},
                               size={"longest_edge": IMAGE})
    proc = SmolVLMProcessor(image_processor=ip, tokenizer=fast, video_processor=SmolVLMVideoProcessor(),
                            image_seq_len=GRID * GRID)
    proc.save_pretrained(path)
    vc = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2, image_size=IMAGE,
              patch_size=PATCH)
    vc.update(vision or {})
    tc = dict(model_type="llama", hidden_size=64, intermediate_size=128, num_hidden_layers=4, num_attention_heads=4,
              num_key_value_heads=2, head_dim=16, vocab_size=len(v), max_position_embeddings=512)
    tc.update(text or {})
    cfg = SmolVLMConfig(image_token_id=v["<image>"], scale_factor=SCALE, vision_config=vc, text_config=tc)
    cfg.save_pretrained(path)
    return path


def config(vlm_dir: str, input_features: Dict[str, Any], output_features: Dict[str, Any], **overrides: Any):
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    kw: Dict[str, Any] = dict(vlm_model_name=vlm_dir, load_vlm_weights=False, resize_imgs_with_padding=(IMAGE, IMAGE),
                              num_vlm_layers=4, chunk_size=10, n_action_steps=10, tokenizer_max_length=12,
                              device="cpu")
    kw.update(overrides)
    return SmolVLAConfig(input_features=dict(input_features), output_features=dict(output_features), **kw)


def policy(cfg, seed: int = 0):
    """LeRobot's SmolVLAPolicy at its initial weights (seed `seed`), in eval mode."""
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    torch.manual_seed(seed)
    return SmolVLAPolicy(cfg).eval()


def stats(state_dim: int, action_dim: int, images: Optional[list] = None) -> Dict[str, Dict[str, torch.Tensor]]:
    out = {"observation.state": {"mean": torch.zeros(state_dim), "std": torch.ones(state_dim)},
           "action": {"mean": torch.zeros(action_dim), "std": torch.ones(action_dim)}}
    for k in images or []:
        out[k] = {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)}
    return out

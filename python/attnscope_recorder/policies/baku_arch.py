"""A BAKU-architecture policy (Haldar, Peng & Pinto, "BAKU: An Efficient Transformer for
Multi-Task Policy Learning", 2024), written from the paper for LIBERO, without history.

Tokens per step, in order: [lang, agentview, eye_in_hand, proprio, action] (N = 5).

- lang: the 384-d all-MiniLM-L6-v2 sentence embedding of the instruction through an MLP to 512.
- agentview, eye_in_hand: one shared ResNet-18 trunk (the stem and the first two stages, GroupNorm
  in place of BatchNorm), FiLM-conditioned on the 512-d language feature after every residual
  block (h <- (1 + gamma) * h + beta), images in [0, 1]; then a spatial-softmax projection (a 1x1
  conv to keypoints, a softmax over the feature map, expected x/y, a linear layer) to 512.
- proprio: 7 joint + 2 gripper positions through an MLP to 512.
- action: a learnable token.
- trunk: a causal GPT, minGPT/nanoGPT-style (8 layers, 4 heads, width 256, pre-LayerNorm, learned
  positions); the 512-d token features are projected to 256 on the way in. Its attention modules
  are `trunk.blocks.<i>.attn`, whose post-softmax probabilities pass through `attn_dropout`.
- action head: an MLP from the trunk's output at the action token to a chunk of 10 actions of 7
  dims (tanh: LIBERO's actions are in [-1, 1]), executed with exponential temporal aggregation
  (ACT's scheme, k = 0.01: the older a prediction for this step, the larger its weight).

`forward` returns {"action_chunk": [B, 10, 7], "action": [B, 7] (the chunk's first action: the
action predicted for the current step), "features": [B, 256] (the trunk's output at the action
token)}. The default targets are `action` = 0.5 * ||a_t||^2 and `action_features` =
0.5 * ||f_t||^2 of those.

`forward` is `encode` (language, both cameras through the shared encoder, proprio: the four
observation tokens [B, 4, 512]) then `actor` (the action token appended, the trunk, the action
head). `actor` is a module without parameters of its own (the checkpoints' keys are unchanged):
what a replay runs again (`recorder(policy, replay=True)` stores its input per step, so a replay
costs one trunk forward).
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..recorder import Recorder
from ..writer import Tokens

TOKEN_LABELS = ["lang", "agentview", "eye_in_hand", "proprio", "action"]
TOKEN_MODALITIES = ["lang", "image", "image", "proprio", "action"]
TOKEN_CAMERAS = ["", "agentview", "eye_in_hand", "", ""]
PROPRIO_NAMES = [f"joint_{i}" for i in range(7)] + ["gripper_left", "gripper_right"]
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
ATTENTION_LAYERS = "trunk.blocks.*.attn"


def mlp(din: int, hidden: List[int], dout: int) -> nn.Sequential:
    layers: List[nn.Module] = []
    d = din
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU(inplace=False)]
        d = h
    layers.append(nn.Linear(d, dout))
    return nn.Sequential(*layers)


def _gn(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, c // 16), c)


class BasicBlock(nn.Module):
    """ResNet-18's residual block, GroupNorm in place of BatchNorm."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = _gn(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = _gn(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), _gn(cout))

    def forward(self, x):
        idt = x if self.downsample is None else self.downsample(x)
        h = F.relu(self.norm1(self.conv1(x)))
        h = self.norm2(self.conv2(h))
        return F.relu(h + idt)


class SpatialSoftmax(nn.Module):
    """Keypoints from a feature map: a 1x1 conv to K maps, a softmax over each map, the expected
    (x, y) in [-1, 1]: [B, 2K]."""

    def __init__(self, cin: int, h: int, w: int, num_kp: int):
        super().__init__()
        self.kp = nn.Conv2d(cin, num_kp, 1)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        self.register_buffer("pos", torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=1))  # [HW, 2]

    def forward(self, x):
        b = x.shape[0]
        k = self.kp(x).flatten(2)  # [B, K, HW]
        p = F.softmax(k, dim=-1)
        return (p @ self.pos).reshape(b, -1)


class FiLMResNetEncoder(nn.Module):
    """The stem and the first two stages of ResNet-18, FiLM after each residual block, then a
    spatial-softmax projection to `out_dim`."""

    def __init__(self, image_size: int = 128, lang_dim: int = 512, out_dim: int = 512, num_kp: int = 64):
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, 64, 7, 2, 3, bias=False), _gn(64), nn.ReLU(), nn.MaxPool2d(3, 2, 1)
        )
        self.blocks = nn.ModuleList(
            [BasicBlock(64, 64), BasicBlock(64, 64), BasicBlock(64, 128, 2), BasicBlock(128, 128)]
        )
        self.film = nn.ModuleList(nn.Linear(lang_dim, 2 * b.conv2.out_channels) for b in self.blocks)
        s = image_size
        for _ in range(3):  # stem conv, maxpool, stage 2
            s = (s + 1) // 2
        self.spatial = SpatialSoftmax(128, s, s, num_kp)
        self.proj = nn.Linear(2 * num_kp, out_dim)

    def forward(self, img, lang):
        h = self.stem(img)
        for block, film in zip(self.blocks, self.film):
            h = block(h)
            c = h.shape[1]
            gb = film(lang).view(-1, 2 * c, 1, 1)
            gamma, beta = gb[:, :c], gb[:, c:]
            h = (1 + gamma) * h + beta
        return self.proj(self.spatial(h))


class CausalSelfAttention(nn.Module):
    def __init__(self, d: int, n_head: int, block_size: int, dropout: float):
        super().__init__()
        assert d % n_head == 0
        self.n_head = n_head
        self.c_attn = nn.Linear(d, 3 * d)
        self.c_proj = nn.Linear(d, d)
        self.attn_dropout = nn.Dropout(dropout)
        self.resid_dropout = nn.Dropout(dropout)
        mask = torch.tril(torch.ones(block_size, block_size)).view(1, 1, block_size, block_size)
        self.register_buffer("bias", mask)

    def forward(self, x):
        B, T, C = x.shape
        q, k, v = self.c_attn(x).split(C, dim=2)
        q = q.view(B, T, self.n_head, C // self.n_head).transpose(1, 2)
        k = k.view(B, T, self.n_head, C // self.n_head).transpose(1, 2)
        v = v.view(B, T, self.n_head, C // self.n_head).transpose(1, 2)
        att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(k.size(-1)))
        att = att.masked_fill(self.bias[:, :, :T, :T] == 0, float("-inf"))
        att = F.softmax(att, dim=-1)
        att = self.attn_dropout(att)
        y = (att @ v).transpose(1, 2).contiguous().view(B, T, C)
        return self.resid_dropout(self.c_proj(y))


class Block(nn.Module):
    def __init__(self, d: int, n_head: int, block_size: int, dropout: float):
        super().__init__()
        self.ln_1 = nn.LayerNorm(d)
        self.attn = CausalSelfAttention(d, n_head, block_size, dropout)
        self.ln_2 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d), nn.Dropout(dropout))

    def forward(self, x):
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


class GPT(nn.Module):
    """A causal GPT over feature tokens: input projection, learned positions, pre-LN blocks."""

    def __init__(self, input_dim=512, n_embd=256, n_layer=8, n_head=4, block_size=5, output_dim=256, dropout=0.1):
        super().__init__()
        self.block_size = block_size
        self.wte = nn.Linear(input_dim, n_embd)
        self.wpe = nn.Embedding(block_size, n_embd)
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList(Block(n_embd, n_head, block_size, dropout) for _ in range(n_layer))
        self.ln_f = nn.LayerNorm(n_embd)
        self.head = nn.Linear(n_embd, output_dim)
        self.apply(self._init)
        for n, p in self.named_parameters():
            if n.endswith("c_proj.weight"):
                nn.init.normal_(p, 0.0, 0.02 / math.sqrt(2 * n_layer))

    @staticmethod
    def _init(m):
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, 0.0, 0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, 0.0, 0.02)

    def forward(self, x):
        t = x.shape[1]
        pos = torch.arange(t, device=x.device)
        h = self.drop(self.wte(x) + self.wpe(pos)[None])
        for b in self.blocks:
            h = b(h)
        return self.head(self.ln_f(h))


class Actor(nn.Module):
    """The action token appended, the trunk and the action head of a `BAKUPolicy`, as one module
    call: obs tokens [B, 4, 512] -> the policy's output dict. It holds no parameters: the
    policy's own `action_token`, `trunk` and `action_head` are used (not registered here, so the
    policy's state dict is what it was)."""

    def __init__(self, policy: "BAKUPolicy"):
        super().__init__()
        object.__setattr__(self, "_owner", policy)

    def forward(self, obs_tokens: torch.Tensor) -> Dict[str, torch.Tensor]:
        p = self._owner
        b = obs_tokens.shape[0]
        tokens = torch.cat([obs_tokens, p.action_token.expand(b, -1, -1)], dim=1)
        h = p.trunk(tokens)
        f = h[:, -1]
        chunk = torch.tanh(p.action_head(f)).view(b, p.num_queries, p.action_dim)
        return {"action_chunk": chunk, "action": chunk[:, 0], "features": f}


class BAKUPolicy(nn.Module):
    def __init__(
        self,
        lang_dim: int = 384,
        repr_dim: int = 512,
        hidden_dim: int = 256,
        n_layer: int = 8,
        n_head: int = 4,
        proprio_dim: int = 9,
        action_dim: int = 7,
        num_queries: int = 10,
        image_size: int = 128,
        num_kp: int = 64,
        dropout: float = 0.1,
    ):
        super().__init__()
        self.config = dict(lang_dim=lang_dim, repr_dim=repr_dim, hidden_dim=hidden_dim, n_layer=n_layer,
                           n_head=n_head, proprio_dim=proprio_dim, action_dim=action_dim,
                           num_queries=num_queries, image_size=image_size, num_kp=num_kp, dropout=dropout)
        self.num_queries, self.action_dim = num_queries, action_dim
        self.lang_proj = mlp(lang_dim, [repr_dim], repr_dim)
        self.encoder = FiLMResNetEncoder(image_size, repr_dim, repr_dim, num_kp)
        self.proprio_proj = mlp(proprio_dim, [repr_dim], repr_dim)
        self.action_token = nn.Parameter(torch.randn(1, 1, repr_dim) * 0.02)
        self.trunk = GPT(repr_dim, hidden_dim, n_layer, n_head, len(TOKEN_LABELS), hidden_dim, dropout)
        self.action_head = mlp(hidden_dim, [hidden_dim, hidden_dim], num_queries * action_dim)
        self.actor = Actor(self)

    def encode(self, lang: torch.Tensor, agentview: torch.Tensor, eye_in_hand: torch.Tensor,
               proprio: torch.Tensor) -> torch.Tensor:
        """The observation tokens [B, 4, 512]: lang, agentview, eye_in_hand, proprio."""
        b = lang.shape[0]
        lf = self.lang_proj(lang)
        # One shared encoder for both cameras: one batched call (agentview first, then eye_in_hand).
        img = self.encoder(torch.cat([agentview, eye_in_hand], 0), torch.cat([lf, lf], 0))
        av, eh = img[:b], img[b:]
        return torch.stack([lf, av, eh, self.proprio_proj(proprio)], dim=1)

    def forward(self, lang: torch.Tensor, agentview: torch.Tensor, eye_in_hand: torch.Tensor,
                proprio: torch.Tensor) -> Dict[str, torch.Tensor]:
        """lang [B, 384]; agentview, eye_in_hand [B, 3, H, W] in [0, 1], upright; proprio [B, 9]."""
        return self.actor(self.encode(lang, agentview, eye_in_hand, proprio))


def tokens() -> Tokens:
    return Tokens(label=TOKEN_LABELS, modality=TOKEN_MODALITIES, camera=TOKEN_CAMERAS,
                  readout=len(TOKEN_LABELS) - 1, mask="causal", step_offset=[0] * len(TOKEN_LABELS))


def target_action(out) -> torch.Tensor:
    return 0.5 * out["action"][0].pow(2).sum()


def target_action_features(out) -> torch.Tensor:
    return 0.5 * out["features"][0].pow(2).sum()


TARGETS = {
    "action": (target_action, "0.5*||a_t||^2 of the action the policy predicts for step t (the first of its chunk, before temporal aggregation)"),
    "action_features": (target_action_features, "0.5*||f_t||^2 of the trunk's output at the action token at step t"),
}

SERIES = {
    "action_chunk": lambda out: out["action_chunk"][0],
    "action_features": lambda out: out["features"][0],
}


def network_action(out) -> torch.Tensor:
    """The action of the step in the network's space: the chunk's first action (before temporal
    aggregation)."""
    return out["action"][0]


# Per camera: the FiLM-conditioned map the spatial softmax reads ([128, 16, 16] for 128 x 128
# images), from the encoder's one batched call (agentview at batch element 0, eye_in_hand at 1:
# a rollout's batch of one); the pixels are the encoder's input. The policy sees upright images.
# Grad-CAM is taken at the last convolution (the last residual block's conv2, [128, 16, 16]): at
# the spatial softmax's input its weights are 0 by construction (spatial.py).
SPATIAL = {
    "agentview": dict(module="encoder.spatial", where="input", call=0, index=0, pixels="encoder",
                      gradcam_module="encoder.blocks.3.conv2"),
    "eye_in_hand": dict(module="encoder.spatial", where="input", call=0, index=1, pixels="encoder",
                        gradcam_module="encoder.blocks.3.conv2"),
}
# FiLM: the encoder's language argument (the projected instruction, as the encoder sees it); the
# trunk's input is the token sequence.
FILM = dict(module="encoder", arg="lang", tokens="trunk")


def recorder(policy: BAKUPolicy, replay: bool = False, spatial: bool = False, spatial_pixels: bool = False,
             film: bool = False, **kw):
    """A `Recorder` on the policy's 8 attention layers with the default targets and series.
    `replay=True`: the actor's input per step (`steps/inputs/obs_tokens`, FORMAT.md); `spatial`:
    both cameras' maps (`SPATIAL`), `spatial_pixels` also on the pixels; `film`: the FiLM
    conditioning's gradient x input (`FILM`). The encoder runs inside the policy's forward, so
    inside the recorded step: nothing else is needed."""
    kw.setdefault("action", network_action)
    # AttCAT's and norm-based attention's per-layer reductions (steps/layer_tokens).
    kw.setdefault("reductions", True)
    if replay:
        kw.setdefault("replay", "actor")
    if spatial or spatial_pixels:
        kw.setdefault("spatial", SPATIAL)
        kw.setdefault("spatial_pixels", spatial_pixels)
    if film:
        kw.setdefault("film", FILM)
    rec = Recorder(policy, ATTENTION_LAYERS, TARGETS, series=SERIES, **kw)
    # What faithfulness's input-level removal of a camera token runs (strategy mean_frame).
    rec.frame_encoder = frame_encoder(policy)
    return rec


def frame_encoder(policy: BAKUPolicy):
    """fn(camera, frame, tokens, present) -> the camera token's vector at the trunk's input for
    `frame` ([H, W, 3] in [0, 1], upright) with the step's own language conditioning: the
    encoder is FiLM'd on the projected instruction, which is the lang token's vector (`tokens`:
    the step's token vectors, `present`: their file token indices; lang is token 0)."""
    def encode(camera: str, frame: np.ndarray, tokens: np.ndarray, present) -> np.ndarray:
        present = list(present)
        if 0 not in present or TOKEN_LABELS[0] != "lang":
            raise ValueError("the lang token (token 0) is not among the step's tokens")
        lf = torch.from_numpy(np.asarray(tokens[present.index(0)], dtype=np.float32))[None]
        img = torch.from_numpy(np.ascontiguousarray(frame, dtype=np.float32)).permute(2, 0, 1)[None]
        with torch.no_grad():
            return policy.encoder(img, lf)[0].double().numpy()

    return encode


class TemporalAggregator:
    """ACT/BAKU temporal ensembling: at step t, every chunk predicted at steps t-K+1..t holds a
    prediction for t; the executed action is their average weighted by exp(-k * i), i = 0 for the
    oldest prediction."""

    def __init__(self, num_queries: int = 10, k: float = 0.01):
        self.num_queries, self.k = num_queries, k
        self.reset()

    def reset(self) -> None:
        self.t = 0
        self.chunks: List[np.ndarray] = []  # chunks predicted at steps t-K+1..t, oldest first

    def __call__(self, chunk) -> np.ndarray:
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.shape[0] != self.num_queries:
            raise ValueError(f"chunk of {chunk.shape[0]} actions, expected {self.num_queries}")
        self.chunks.append(chunk)
        if len(self.chunks) > self.num_queries:
            self.chunks.pop(0)
        n = len(self.chunks)
        # The chunk predicted i steps ago (of the kept n) holds this step's action at index i.
        preds = np.stack([c[n - 1 - j] for j, c in enumerate(self.chunks)])  # oldest first
        w = np.exp(-self.k * np.arange(n))
        w = w / w.sum()
        self.t += 1
        return (w[:, None] * preds).sum(0)


def image_to_tensor(img: np.ndarray, origin: str = "upper") -> torch.Tensor:
    """uint8 [H, W, 3] -> float [1, 3, H, W] in [0, 1], upright (flipped when origin='lower')."""
    a = np.asarray(img)
    if origin == "lower":
        a = a[::-1]
    return torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1).float().div(255.0)[None]


def build(seed: int = 0, image_size: int = 128, checkpoint: Optional[str] = None) -> BAKUPolicy:
    """The policy, from a seed (random init) or a checkpoint written by `save`."""
    torch.manual_seed(seed)
    if checkpoint:
        state = torch.load(checkpoint, map_location="cpu")
        policy = BAKUPolicy(**state["config"])
        policy.load_state_dict(state["model"])
    else:
        policy = BAKUPolicy(image_size=image_size)
    return policy.eval()


def faithfulness_recorder(f, options) -> Tuple[Recorder, str]:
    """The `--policy baku-arch` of `python -m attnscope_recorder.faithfulness`: the recorder (with
    replay) of the policy that recorded the episode `f` (an open h5py file), from the command
    line's options (`seed`, `checkpoint`; the random init's image size is the file's agentview
    frames'); and a note naming the weights."""
    seed, checkpoint = getattr(options, "seed", 0), getattr(options, "checkpoint", None)
    size = int(f["frames/agentview"].shape[1]) if "frames/agentview" in f else 128
    policy = build(seed=seed, image_size=size, checkpoint=checkpoint)
    return recorder(policy, replay=True), (checkpoint or f"baku_arch random init, seed {seed}")


def save(policy: BAKUPolicy, path: str) -> None:
    torch.save({"config": policy.config, "model": policy.state_dict()}, path)

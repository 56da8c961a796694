"""The Action Chunking Transformer: a CVAE over action chunks (Zhao et al., 2023).

Shapes (B batch, C chunk, S state 13, A action 1, D width, h x w layer4 map)::

    CVAE encoder (training only)
        [CLS, state, action_1..action_C] + fixed 1-D sine table
        -> n_vae_encoder_layers transformer encoder layers (padded actions masked)
        -> CLS output -> Linear -> (mu, log var), each (B, latent)
        z = mu + exp(log var / 2) * eps;   at inference z = 0
    Transformer encoder
        [latent_proj(z), state_proj(state)] with learned position embeddings
        + image tokens: ResNet18 layer4 -> 1x1 conv to D -> h*w tokens with
          a 2-D sine position embedding
        -> n_encoder_layers encoder layers
    Transformer decoder
        C zero queries with learned query position embeddings
        -> n_decoder_layers decoder layers (self-attention, cross-attention to
           the encoder output) -> LayerNorm -> Linear(D, A): the action chunk

The layers are DETR's post-norm layers (``pre_norm`` False, as ACT): the
position embedding is added to the queries and keys of each attention, not to
the values.  The original ACT builds 7 decoder layers but returns the first
layer's output, so layers 2-7 never affect anything (tonyzhaozh/act#25); the
default here is one decoder layer, as in LeRobot, and with several layers the
last one's output is used.

The model works in normalised units: it takes raw uint8 images (B, H, W, 3)
and the raw state, and normalises them itself from buffers that
:meth:`ACT.set_stats` fills from the training set (state and action mean/std;
ImageNet mean/std for the images) -- so a checkpoint's weights carry
everything needed to act.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterator

from squeezelab.agents.act._torch import F, nn, torch
from squeezelab.agents.act.resnet import FEATURE_CHANNELS, ResNet18, calibrate_frozen_bn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ModelSpec:
    """The architecture: the ACTConfig fields that shape the weights, plus the data's dimensions."""

    state_dim: int
    action_dim: int
    chunk_size: int
    image_size: tuple[int, int]
    dim_model: int = 512
    n_heads: int = 8
    dim_feedforward: int = 3200
    n_encoder_layers: int = 4
    n_decoder_layers: int = 1
    n_vae_encoder_layers: int = 4
    latent_dim: int = 32
    use_vae: bool = True
    dropout: float = 0.1
    pre_norm: bool = False
    drop_inputs: tuple[str, ...] = ()      # input ablation: "image", "tactile", "opening" (zeroed in decode)

    @classmethod
    def from_config(cls, cfg: Any, state_dim: int, action_dim: int, image_size: tuple[int, int]) -> "ModelSpec":
        names = ("chunk_size", "dim_model", "n_heads", "dim_feedforward", "n_encoder_layers", "n_decoder_layers",
                 "n_vae_encoder_layers", "latent_dim", "use_vae", "dropout", "pre_norm", "drop_inputs")
        return cls(state_dim=state_dim, action_dim=action_dim, image_size=tuple(image_size),  # type: ignore[arg-type]
                   **{n: getattr(cfg, n) for n in names})

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelSpec":
        d = dict(d)
        d["image_size"] = tuple(d["image_size"])
        d["drop_inputs"] = tuple(d.get("drop_inputs", ()))     # checkpoints from before the option
        return cls(**d)


# ---------------------------------------------------------------------------
# Position embeddings
# ---------------------------------------------------------------------------


def sine_table_1d(n_positions: int, dim: int) -> torch.Tensor:
    """Fixed sinusoid table (n_positions, dim): even channels sin, odd channels cos,
    frequency 1 / 10000^(2 floor(i/2) / dim) -- the Transformer's, used by ACT's CVAE encoder."""
    pos = torch.arange(n_positions, dtype=torch.float64)[:, None]
    i = torch.arange(dim, dtype=torch.float64)[None, :]
    angle = pos / torch.pow(10000.0, 2 * torch.div(i, 2, rounding_mode="floor") / dim)
    table = torch.where(i.long() % 2 == 0, torch.sin(angle), torch.cos(angle))
    return table.float()


def sine_embedding_2d(h: int, w: int, dim: int, temperature: float = 10000.0) -> torch.Tensor:
    """DETR's normalised 2-D sine embedding for an h x w map: (h*w, dim), row-major.

    The first dim/2 channels encode the row, the last dim/2 the column; the
    coordinates run (1..n)/n * 2 pi, and within each half the channels
    alternate sin, cos over geometrically spaced frequencies.
    """
    half = dim // 2
    eps = 1e-6
    y = torch.arange(1, h + 1, dtype=torch.float64) / (h + eps) * 2 * math.pi
    x = torch.arange(1, w + 1, dtype=torch.float64) / (w + eps) * 2 * math.pi
    i = torch.arange(half, dtype=torch.float64)
    freq = torch.pow(temperature, 2 * torch.div(i, 2, rounding_mode="floor") / half)

    def encode(coord: torch.Tensor) -> torch.Tensor:       # (n,) -> (n, half)
        a = coord[:, None] / freq[None, :]
        return torch.stack((torch.sin(a[:, 0::2]), torch.cos(a[:, 1::2])), dim=-1).flatten(1)

    ey, ex = encode(y), encode(x)                            # (h, half), (w, half)
    grid = torch.cat((ey[:, None, :].expand(h, w, half), ex[None, :, :].expand(h, w, half)), dim=-1)
    return grid.reshape(h * w, dim).float()


# ---------------------------------------------------------------------------
# Transformer layers (DETR / ACT style: position added to queries and keys)
# ---------------------------------------------------------------------------


def _with_pos(x: torch.Tensor, pos: torch.Tensor | None) -> torch.Tensor:
    return x if pos is None else x + pos


class FeedForward(nn.Module):
    def __init__(self, dim: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.linear1 = nn.Linear(dim, hidden)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear2(self.dropout(F.relu(self.linear1(x))))


class EncoderLayer(nn.Module):
    def __init__(self, dim: int, heads: int, ff: int, dropout: float, pre_norm: bool) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.ff = FeedForward(dim, ff, dropout)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.pre_norm = pre_norm

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None,
                key_padding_mask: torch.Tensor | None = None) -> torch.Tensor:
        if self.pre_norm:
            h = self.norm1(x)
            qk = _with_pos(h, pos)
            x = x + self.dropout1(self.self_attn(qk, qk, h, key_padding_mask=key_padding_mask,
                                                 need_weights=False)[0])
            return x + self.dropout2(self.ff(self.norm2(x)))
        qk = _with_pos(x, pos)
        x = self.norm1(x + self.dropout1(self.self_attn(qk, qk, x, key_padding_mask=key_padding_mask,
                                                        need_weights=False)[0]))
        return self.norm2(x + self.dropout2(self.ff(x)))


class DecoderLayer(nn.Module):
    def __init__(self, dim: int, heads: int, ff: int, dropout: float, pre_norm: bool) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.ff = FeedForward(dim, ff, dropout)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.norm3 = nn.LayerNorm(dim)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)
        self.pre_norm = pre_norm

    def forward(self, x: torch.Tensor, memory: torch.Tensor, query_pos: torch.Tensor,
                memory_pos: torch.Tensor | None) -> torch.Tensor:
        k_mem = _with_pos(memory, memory_pos)
        if self.pre_norm:
            h = self.norm1(x)
            qk = h + query_pos
            x = x + self.dropout1(self.self_attn(qk, qk, h, need_weights=False)[0])
            h = self.norm2(x)
            x = x + self.dropout2(self.cross_attn(h + query_pos, k_mem, memory, need_weights=False)[0])
            return x + self.dropout3(self.ff(self.norm3(x)))
        qk = x + query_pos
        x = self.norm1(x + self.dropout1(self.self_attn(qk, qk, x, need_weights=False)[0]))
        x = self.norm2(x + self.dropout2(self.cross_attn(x + query_pos, k_mem, memory, need_weights=False)[0]))
        return self.norm3(x + self.dropout3(self.ff(x)))


class Encoder(nn.Module):
    def __init__(self, n_layers: int, dim: int, heads: int, ff: int, dropout: float, pre_norm: bool) -> None:
        super().__init__()
        self.layers = nn.ModuleList(EncoderLayer(dim, heads, ff, dropout, pre_norm) for _ in range(n_layers))
        # DETR: a final norm only in the pre-norm variant
        self.norm = nn.LayerNorm(dim) if pre_norm else nn.Identity()

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None,
                key_padding_mask: torch.Tensor | None = None) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x, pos, key_padding_mask)
        return self.norm(x)


class Decoder(nn.Module):
    def __init__(self, n_layers: int, dim: int, heads: int, ff: int, dropout: float, pre_norm: bool) -> None:
        super().__init__()
        self.layers = nn.ModuleList(DecoderLayer(dim, heads, ff, dropout, pre_norm) for _ in range(n_layers))
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, memory: torch.Tensor, query_pos: torch.Tensor,
                memory_pos: torch.Tensor | None) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x, memory, query_pos, memory_pos)
        return self.norm(x)          # the last layer's output (see the module note on act#25)


# ---------------------------------------------------------------------------
# The model
# ---------------------------------------------------------------------------


@dataclass
class ACTOutput:
    actions: torch.Tensor                 # (B, C, A) normalised
    mu: torch.Tensor | None = None        # (B, latent), training with the CVAE only
    logvar: torch.Tensor | None = None


class ACT(nn.Module):
    """ACT with a ResNet18 backbone; see the module docstring for the data flow."""

    def __init__(self, spec: ModelSpec) -> None:
        super().__init__()
        self.spec = spec
        d = spec.dim_model
        self.backbone = ResNet18(include_fc=False)
        self.input_proj = nn.Conv2d(FEATURE_CHANNELS, d, kernel_size=1)
        self.state_proj = nn.Linear(spec.state_dim, d)
        self.latent_proj = nn.Linear(spec.latent_dim, d)
        self.token_pos = nn.Embedding(2, d)                  # latent and state tokens
        self.encoder = Encoder(spec.n_encoder_layers, d, spec.n_heads, spec.dim_feedforward, spec.dropout,
                               spec.pre_norm)
        self.decoder = Decoder(spec.n_decoder_layers, d, spec.n_heads, spec.dim_feedforward, spec.dropout,
                               spec.pre_norm)
        self.query_pos = nn.Embedding(spec.chunk_size, d)
        self.action_head = nn.Linear(d, spec.action_dim)
        if spec.use_vae:
            self.vae_cls = nn.Embedding(1, d)
            self.vae_state_proj = nn.Linear(spec.state_dim, d)
            self.vae_action_proj = nn.Linear(spec.action_dim, d)
            self.vae_encoder = Encoder(spec.n_vae_encoder_layers, d, spec.n_heads, spec.dim_feedforward,
                                       spec.dropout, spec.pre_norm)
            self.vae_latent = nn.Linear(d, 2 * spec.latent_dim)
            self.register_buffer("vae_pos", sine_table_1d(2 + spec.chunk_size, d), persistent=False)
        # Input ablation: which state entries the policy sees (0: the opening, 1..: the taxels).
        keep = torch.ones(spec.state_dim)
        if "opening" in spec.drop_inputs:
            keep[0] = 0.0
        if "tactile" in spec.drop_inputs:
            keep[1:] = 0.0
        self.register_buffer("state_keep", keep, persistent=False)
        # Normalisation (filled by set_stats; saved with the weights)
        self.register_buffer("state_mean", torch.zeros(spec.state_dim))
        self.register_buffer("state_std", torch.ones(spec.state_dim))
        self.register_buffer("action_mean", torch.zeros(spec.action_dim))
        self.register_buffer("action_std", torch.ones(spec.action_dim))
        # uint8 pixel v -> (v / 255 - mean) / std  ==  v * pixel_scale + pixel_shift
        mean = torch.tensor(IMAGENET_MEAN)
        std = torch.tensor(IMAGENET_STD)
        self.register_buffer("pixel_scale", (1.0 / (255.0 * std)).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_shift", (-mean / std).view(1, 3, 1, 1), persistent=False)
        self._pos_cache: dict[tuple[int, int, str], torch.Tensor] = {}
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        # DETR: Xavier-uniform for every transformer matrix (the backbone keeps torchvision's init)
        for name, p in self.named_parameters():
            if not name.startswith("backbone.") and p.dim() > 1:
                nn.init.xavier_uniform_(p)

    # -- parameter groups ------------------------------------------------------------
    def backbone_parameters(self) -> Iterator[nn.Parameter]:
        return (p for p in self.backbone.parameters() if p.requires_grad)

    def head_parameters(self) -> Iterator[nn.Parameter]:
        return (p for n, p in self.named_parameters() if not n.startswith("backbone.") and p.requires_grad)

    # -- normalisation ---------------------------------------------------------------
    @torch.no_grad()
    def set_stats(self, stats: dict[str, Any]) -> None:
        """Copy the training set's state/action mean and std (lists or tensors) into the buffers."""
        for key in ("state_mean", "state_std", "action_mean", "action_std"):
            value = torch.as_tensor(stats[key], dtype=torch.float32)
            buf = getattr(self, key)
            if value.shape != buf.shape:
                raise ValueError(f"normalisation {key} has shape {tuple(value.shape)}, expected {tuple(buf.shape)}")
            buf.copy_(value)

    def stats(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).tolist() for k in ("state_mean", "state_std", "action_mean", "action_std")}

    def normalise_images(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, H, W, 3) -> float (B, 3, H, W) in channels-last memory, ImageNet-normalised.

        ``permute`` of an NHWC tensor *is* a channels-last NCHW view, so no copy
        is made before the (format-preserving) arithmetic.
        """
        if images.dtype != torch.uint8 or images.dim() != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be uint8 (B, H, W, 3), got {images.dtype} {tuple(images.shape)}")
        x = images.permute(0, 3, 1, 2).float()
        x = x.contiguous(memory_format=torch.channels_last)
        h, w = self.spec.image_size
        if x.shape[-2:] != (h, w):
            x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
        return x * self.pixel_scale + self.pixel_shift

    def normalise_state(self, state: torch.Tensor) -> torch.Tensor:
        return (state.float() - self.state_mean) / self.state_std

    def normalise_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions.float() - self.action_mean) / self.action_std

    def unnormalise_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return actions.float() * self.action_std + self.action_mean

    @torch.no_grad()
    def calibrate_backbone(self, images: torch.Tensor) -> None:
        """Set the frozen batch norms from a batch of uint8 images (backbone trained from scratch)."""
        calibrate_frozen_bn(self.backbone, self.normalise_images(images))

    # -- forward ---------------------------------------------------------------------
    def _image_pos(self, h: int, w: int, like: torch.Tensor) -> torch.Tensor:
        key = (h, w, str(like.device))
        pos = self._pos_cache.get(key)
        if pos is None:
            pos = sine_embedding_2d(h, w, self.spec.dim_model).to(like.device)
            self._pos_cache[key] = pos
        return pos.to(like.dtype)

    def encode_latent(self, state_n: torch.Tensor, actions_n: torch.Tensor,
                      is_pad: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The CVAE encoder: (mu, log var) of the style latent given state and action chunk."""
        b = state_n.shape[0]
        tokens = torch.cat((self.vae_cls.weight.expand(b, 1, -1), self.vae_state_proj(state_n)[:, None],
                            self.vae_action_proj(actions_n)), dim=1)
        mask = None
        if is_pad is not None:
            mask = torch.cat((torch.zeros(b, 2, dtype=torch.bool, device=is_pad.device), is_pad), dim=1)
        out = self.vae_encoder(tokens, self.vae_pos[None].to(tokens.dtype), mask)
        stats = self.vae_latent(out[:, 0]).float()
        mu, logvar = stats.chunk(2, dim=-1)
        return mu, logvar

    def forward(self, images: torch.Tensor, state: torch.Tensor, actions: torch.Tensor | None = None,
                is_pad: torch.Tensor | None = None, sample_latent: bool = True) -> ACTOutput:
        """Predict a normalised action chunk.

        ``images`` uint8 (B, H, W, 3), ``state`` raw (B, S); ``actions`` raw
        (B, C, A) and ``is_pad`` (B, C) only for training: with them (and the
        CVAE on) the latent comes from the encoder (sampled, or its mean when
        ``sample_latent`` is False); without them it is zero.
        """
        b = state.shape[0]
        state_n = self.normalise_state(state)
        mu = logvar = None
        if self.spec.use_vae and actions is not None:
            mu, logvar = self.encode_latent(state_n, self.normalise_actions(actions), is_pad)
            z = mu + torch.exp(0.5 * logvar) * torch.randn_like(mu) if sample_latent else mu
        else:
            z = state_n.new_zeros(b, self.spec.latent_dim)
        return ACTOutput(self.decode(self.normalise_images(images), state_n, z), mu, logvar)

    def decode(self, images_n: torch.Tensor, state_n: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """The policy proper: normalised images (B, 3, h, w), normalised state, latent -> normalised chunk.

        Everything the agent runs at inference goes through here (the exported
        OpenVINO graph too, :mod:`.ov_runtime`), so there is one definition.
        """
        b = state_n.shape[0]
        if self.spec.drop_inputs:                     # input ablation (ModelSpec.drop_inputs)
            if "image" in self.spec.drop_inputs:
                images_n = torch.zeros_like(images_n)
            state_n = state_n * self.state_keep.to(state_n.dtype)
        feat = self.input_proj(self.backbone.features(images_n))                         # (B, D, h, w)
        h, w = feat.shape[-2:]
        img_tokens = feat.flatten(2).transpose(1, 2)                                      # (B, h*w, D)
        tokens = torch.cat((self.latent_proj(z.to(img_tokens.dtype))[:, None],
                            self.state_proj(state_n)[:, None].to(img_tokens.dtype), img_tokens), dim=1)
        pos = torch.cat((self.token_pos.weight.to(tokens.dtype), self._image_pos(h, w, tokens)), dim=0)[None]
        memory = self.encoder(tokens, pos)
        query_pos = self.query_pos.weight[None].to(memory.dtype).expand(b, -1, -1)
        out = self.decoder(torch.zeros_like(query_pos), memory, query_pos, pos)
        return self.action_head(out).float()

    @torch.no_grad()
    def predict(self, images: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Raw (un-normalised) action chunk (B, C, A) for uint8 images and raw state, zero latent."""
        return self.unnormalise_actions(self.forward(images, state).actions)


def act_loss(out: ACTOutput, target_n: torch.Tensor, is_pad: torch.Tensor, kl_weight: float) -> dict[str, torch.Tensor]:
    """L1 over the valid (not padded) steps of the chunk + kl_weight * KL(q(z|s,a) || N(0, I)).

    The L1 is the mean over valid elements only -- padded steps are neither
    in the numerator nor the denominator.  The KL is summed over the latent
    and averaged over the batch, as in ACT.
    """
    valid = (~is_pad).to(target_n.dtype)[..., None]                # (B, C, 1)
    err = (out.actions.float() - target_n.float()).abs() * valid
    l1 = err.sum() / (valid.sum() * target_n.shape[-1]).clamp(min=1.0)
    if out.mu is not None and out.logvar is not None:
        kl = (-0.5 * (1 + out.logvar - out.mu.pow(2) - out.logvar.exp())).sum(-1).mean()
    else:
        kl = l1.new_zeros(())
    return {"loss": l1 + kl_weight * kl, "l1": l1, "kl": kl}


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())

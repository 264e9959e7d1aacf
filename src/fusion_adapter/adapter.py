"""FeatureFusionAdapter: TOTEM's per-pixel fusion of a frozen tracker's features with side features.

At every pixel the tokens ``[main, side_1 .. side_K, query]`` pass through a short post-norm
transformer encoder (no positional embedding, no attention across pixels); the query token's output
goes through the projection phi (1x1 conv d -> 4d -> main_dim with ReLU) and an output normalisation
that matches the frozen feature space (pytracking's InstanceL2Norm by default), so the fused map can
replace the tracker's own features in front of its head.

All pixels of all images form one batch of sequences of length K+2. Tokens are kept as a
(T, N, d) block so every projection is one large matrix multiply, attention over T=3 tokens is a
few broadcast products instead of a fused kernel made for long sequences, and the last layer
computes only the token that is read out.

In bfloat16/float16 (under autocast, or with weights in that dtype) the layers take another path, measured
per op in docs/benchmarks.md: separate contiguous q/k/v projections, the per-head sums of the 3x3
attention as matrix multiplies with a 0/1 head indicator (elementwise reductions over 32 channels are
slow in bf16), and on a CPU without autograd oneDNN's linear kernels with the ReLU fused. LayerNorm and
softmax accumulate in float32 inside their kernels, and the output normalisation runs in float32; the
output has the dtype of ``main``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import kornia
import torch
import torch.nn.functional as F
from torch import nn

from .binding import TrackerBinding
from .errors import FusionAdapterError
from .nn.linear import linear
from .nn.normalization import InstanceL2Norm, head_feature_scale
from .precision import compute_dtype

#: The newest config version this release reads. A config is written with the oldest version that describes it:
#: 1 for the forms every release knows (the paper's module and its ablations), 2 for a residual form, so that an
#: older release refuses a residual adapter (asking for an upgrade) instead of computing it as the paper's module.
CONFIG_VERSION = 2
FUSIONS = ("transformer", "ffn")
PROJECTIONS = ("mlp", "none")
OUT_NORMS = ("l2", "instance", "none")
#: "none": the paper's module (its output replaces the features); "zero": the features plus the module's output,
#: whose last layer starts at zero; "gated": that output weighted per pixel by a gate read from the input tokens.
RESIDUALS = ("none", "zero", "gated")
#: Fields a version-1 config does not have, with the value that means their absence.
_VERSION_2_DEFAULTS = {"residual": "none"}


def head_indicators(d_model: int, nhead: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(d, h) and (h, d) 0/1 matrices mapping channels to their attention head: per-head sums as matmuls.

    Built per call (microseconds), never cached: a cache would keep tensors made while tracing an export.
    """
    head = torch.arange(d_model, device=like.device) // (d_model // nhead)
    down = (head[:, None] == torch.arange(nhead, device=like.device)[None]).to(like.dtype)
    return down, down.t().contiguous()


@dataclass
class AdapterConfig:
    """Everything that defines an adapter's architecture; saved in adapter.json and rebuilt from it.

    ``fusion="ffn"`` is the paper's FFN ablation (an MLP over the concatenated tokens, sized to the
    transformer's parameter count); ``use_query=False`` reads the output at the main token;
    ``projection="none"`` drops phi; ``side_only=True`` is step 1 of the recipe, in which the first
    side stream stands in for the main features.

    ``residual`` (not in the paper) makes the fusion do no harm at the start: ``"zero"`` adds the module's output
    to the frozen features instead of replacing them, with phi's last layer initialised to zero, so the fused
    features start equal to the frozen ones (up to the output norm's rounding); ``"gated"`` also weights that
    output per pixel by a gate in (0, 1), an MLP over the pixel's input tokens (main and side streams), which
    decides where to fuse. ``version`` is the config's format version (see :data:`CONFIG_VERSION`).
    """

    main_dim: int
    side_dims: tuple[int, ...] = (256,)
    d_model: int = 256
    num_layers: int = 4
    nhead: int = 8
    dim_feedforward: int = 2048
    dropout: float = 0.1
    use_query: bool = True
    fusion: str = "transformer"
    projection: str = "mlp"
    projection_dim: int = 1024
    out_norm: str = "l2"
    out_norm_scale: float | None = None
    ffn_layers: int = 8
    side_only: bool = False
    residual: str = "none"
    version: int = field(default=1)

    def __post_init__(self) -> None:
        self.side_dims = tuple(int(c) for c in self.side_dims)
        self.validate()
        if any(getattr(self, key) != value for key, value in _VERSION_2_DEFAULTS.items()):
            self.version = max(self.version, 2)

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent option and how to fix it."""
        def positive(name: str) -> None:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise FusionAdapterError(f"AdapterConfig.{name} must be a positive int, got {value!r}")

        for name in ("main_dim", "d_model", "num_layers", "nhead", "dim_feedforward", "projection_dim", "ffn_layers"):
            positive(name)
        if not self.side_dims or any(c <= 0 for c in self.side_dims):
            raise FusionAdapterError(
                f"AdapterConfig.side_dims must list the channel count of each side stream (at least one), "
                f"got {self.side_dims!r}"
            )
        if self.d_model % self.nhead:
            raise FusionAdapterError(
                f"d_model={self.d_model} is not divisible by nhead={self.nhead}; pick nhead dividing d_model"
            )
        if self.fusion not in FUSIONS:
            raise FusionAdapterError(f"unknown fusion {self.fusion!r}; choose one of {FUSIONS}")
        if self.projection not in PROJECTIONS:
            raise FusionAdapterError(f"unknown projection {self.projection!r}; choose one of {PROJECTIONS}")
        if self.out_norm not in OUT_NORMS:
            raise FusionAdapterError(f"unknown out_norm {self.out_norm!r}; choose one of {OUT_NORMS}")
        if self.projection == "none" and self.d_model != self.main_dim:
            raise FusionAdapterError(
                f'projection="none" needs d_model == main_dim (got {self.d_model} and {self.main_dim}); '
                'keep projection="mlp" or set d_model to the main feature dimension'
            )
        if self.fusion == "ffn" and self.ffn_layers < 2:
            raise FusionAdapterError("fusion='ffn' needs ffn_layers >= 2 (input and output layers)")
        if not 0.0 <= self.dropout < 1.0:
            raise FusionAdapterError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.residual not in RESIDUALS:
            raise FusionAdapterError(f"unknown residual {self.residual!r}; choose one of {RESIDUALS}")
        if self.residual != "none" and self.projection == "none":
            raise FusionAdapterError(
                f'residual={self.residual!r} starts from a zero-initialised last layer of phi, so it needs '
                'projection="mlp"; keep phi or use residual="none"'
            )

    @property
    def l2_norm_scale(self) -> float:
        """The InstanceL2Norm scale of an ``out_norm='l2'`` output: ``out_norm_scale``, else pytracking's
        sqrt(1 / main_dim) for a 1 x 1 filter."""
        return self.out_norm_scale if self.out_norm_scale is not None else head_feature_scale(self.main_dim)

    @property
    def num_tokens(self) -> int:
        """Tokens per pixel: main, each side stream, and the query token when used (never in FFN fusion)."""
        return 1 + len(self.side_dims) + int(self.use_query and self.fusion == "transformer")

    def to_dict(self) -> dict:
        """Plain data (adapter.json); fields at the value that means their absence are left out, so a config of
        the paper's forms is written exactly as releases before them wrote it (and keeps its identity)."""
        data = asdict(self)
        data["side_dims"] = list(self.side_dims)
        for key, value in _VERSION_2_DEFAULTS.items():
            if data[key] == value:
                del data[key]
        return data

    @classmethod
    def from_dict(cls, data: dict) -> AdapterConfig:
        """Rebuild from a saved dict; keys from a newer release are ignored with a warning."""
        version = int(data.get("version", CONFIG_VERSION))
        if version > CONFIG_VERSION:
            raise FusionAdapterError(
                f"adapter config version {version} is newer than this fusion-adapter understands "
                f"({CONFIG_VERSION}); upgrade fusion-adapter to load it"
            )
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            warnings.warn(f"ignoring adapter config keys this version does not know: {unknown}", stacklevel=2)
        return cls(**{k: v for k, v in data.items() if k in known})


class FusionEncoderLayer(nn.Module):
    """A post-norm transformer encoder layer (DETR/ToMP style, ReLU) over a (T, N, d) token block.

    Parameters mirror nn.TransformerEncoderLayer (in_proj = the stacked q/k/v projection), so the two
    compute the same function; ``read_only`` makes the layer return only one token's output.
    """

    def __init__(self, d_model: int, nhead: int, dim_feedforward: int, dropout: float) -> None:
        super().__init__()
        self.nhead = nhead
        self.in_proj = nn.Linear(d_model, 3 * d_model)
        self.out_proj = nn.Linear(d_model, d_model)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.dropout = dropout

    def forward(self, tokens: torch.Tensor, read_only: int | None = None) -> torch.Tensor:
        """(T, N, d) -> (T, N, d), or (N, d) for token ``read_only`` when given."""
        if tokens.dtype in (torch.bfloat16, torch.float16):
            return self._forward_low_precision(tokens, read_only)
        num_tokens, num_pixels, d_model = tokens.shape
        head_dim = d_model // self.nhead
        drop = self.dropout if self.training else 0.0
        scale = head_dim**-0.5
        if read_only is None:
            qkv = self.in_proj(tokens.reshape(-1, d_model)).view(num_tokens, num_pixels, 3, self.nhead, head_dim)
            q, k, v = qkv.unbind(2)
            # scores[t, s, n, h] = <q_t, k_s>: broadcast products beat batched 3x3 matmuls at this length
            scores = (q.unsqueeze(1) * k.unsqueeze(0)).sum(-1).mul_(scale)
            weights = F.dropout(scores.softmax(dim=1), drop, self.training)
            mixed = (weights.unsqueeze(-1) * v.unsqueeze(0)).sum(1)
            residual = tokens
        else:
            kv = F.linear(tokens.reshape(-1, d_model), self.in_proj.weight[d_model:], self.in_proj.bias[d_model:])
            k, v = kv.view(num_tokens, num_pixels, 2, self.nhead, head_dim).unbind(2)
            residual = tokens[read_only]
            q = F.linear(residual, self.in_proj.weight[:d_model], self.in_proj.bias[:d_model])
            q = q.view(num_pixels, self.nhead, head_dim)
            scores = (q.unsqueeze(0) * k).sum(-1).mul_(scale)
            weights = F.dropout(scores.softmax(dim=0), drop, self.training)
            mixed = (weights.unsqueeze(-1) * v).sum(0)
        shape = residual.shape
        # In-place ops below touch only tensors autograd does not save, so they are safe in training too.
        attended = F.dropout(self.out_proj(mixed.reshape(-1, d_model)), drop, self.training)
        x = self.norm1(attended.add_(residual.reshape(-1, d_model)))
        hidden = F.dropout(F.relu(self.linear1(x), inplace=True), drop, self.training)
        x = self.norm2(F.dropout(self.linear2(hidden), drop, self.training).add_(x))
        return x.view(shape)

    def _forward_low_precision(self, tokens: torch.Tensor, read_only: int | None) -> torch.Tensor:
        """The same function for bf16/fp16 tokens, shaped for the kernels that are fast in those dtypes."""
        num_tokens, num_pixels, d_model = tokens.shape
        drop = self.dropout if self.training else 0.0
        down, up = head_indicators(d_model, self.nhead, tokens)
        weight, bias = self.in_proj.weight, self.in_proj.bias
        flat = tokens.reshape(-1, d_model)
        residual = tokens if read_only is None else tokens[read_only : read_only + 1]
        queries = residual.shape[0]
        q = linear(residual.reshape(-1, d_model), weight[:d_model], bias[:d_model])
        k = linear(flat, weight[d_model : 2 * d_model], bias[d_model : 2 * d_model])
        v = linear(flat, weight[2 * d_model :], bias[2 * d_model :]).view(num_tokens, num_pixels, d_model)
        products = q.view(queries, 1, num_pixels, d_model) * k.view(1, num_tokens, num_pixels, d_model)
        scores = torch.matmul(products, down).mul_((d_model // self.nhead) ** -0.5)  # (Tq, T, N, heads)
        weights = torch.matmul(F.dropout(scores.softmax(dim=1), drop, self.training), up)  # per channel
        mixed = weights[:, 0] * v[0]
        for s in range(1, num_tokens):  # in place is safe: the products' backward needs their inputs only
            mixed.addcmul_(weights[:, s], v[s])
        out_proj, linear1, linear2 = self.out_proj, self.linear1, self.linear2
        mixed, residual_rows = mixed.reshape(-1, d_model), residual.reshape(-1, d_model)
        if drop:  # dropout comes between each projection and its residual add
            attended = F.dropout(linear(mixed, out_proj.weight, out_proj.bias), drop, self.training)
            x = self.norm1(attended.add_(residual_rows))
            hidden = F.dropout(linear(x, linear1.weight, linear1.bias, relu=True), drop, self.training)
            x = self.norm2(F.dropout(linear(hidden, linear2.weight, linear2.bias), drop, self.training).add_(x))
        else:
            x = self.norm1(linear(mixed, out_proj.weight, out_proj.bias, residual=residual_rows))
            hidden = linear(x, linear1.weight, linear1.bias, relu=True)
            x = self.norm2(linear(hidden, linear2.weight, linear2.bias, residual=x))
        return x.view(residual.shape) if read_only is None else x.view(num_pixels, d_model)

    def to_standard(self) -> nn.TransformerEncoderLayer:
        """The same layer as a stock seq-first nn.TransformerEncoderLayer (for checks and benchmarks)."""
        d_model = self.in_proj.in_features
        standard = nn.TransformerEncoderLayer(d_model, self.nhead, self.linear1.out_features, dropout=self.dropout)
        with torch.no_grad():
            standard.self_attn.in_proj_weight.copy_(self.in_proj.weight)
            standard.self_attn.in_proj_bias.copy_(self.in_proj.bias)
        standard.self_attn.out_proj.load_state_dict(self.out_proj.state_dict())
        for name in ("linear1", "linear2", "norm1", "norm2"):
            getattr(standard, name).load_state_dict(getattr(self, name).state_dict())
        return standard.train(self.training)


class FusionMLP(nn.Module):
    """The FFN-fusion ablation: an MLP over the concatenated tokens of one pixel."""

    def __init__(self, in_dim: int, width: int, out_dim: int, num_layers: int, dropout: float) -> None:
        super().__init__()
        dims = [in_dim] + [width] * (num_layers - 1) + [out_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.dropout = dropout

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """(T, N, d) -> (N, out_dim)."""
        x = tokens.permute(1, 0, 2).reshape(tokens.shape[1], -1)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            if i < last and x.dtype == torch.bfloat16:
                x = F.dropout(linear(x, layer.weight, layer.bias, relu=True), self.dropout, self.training)
            else:
                x = layer(x)
                if i < last:
                    x = F.dropout(F.relu(x), self.dropout, self.training)
        return x


def encoder_parameter_count(d_model: int, num_layers: int, dim_feedforward: int, use_query: bool = True) -> int:
    """Parameters of the transformer fusion (layers plus query token), the FFN ablation's budget."""
    attention = 4 * d_model * d_model + 4 * d_model
    per_layer = attention + 2 * d_model * dim_feedforward + dim_feedforward + d_model + 4 * d_model
    return num_layers * per_layer + (d_model if use_query else 0)


def matched_ffn_width(in_dim: int, out_dim: int, num_layers: int, budget: int) -> int:
    """Hidden width of a ``num_layers`` MLP in_dim -> w ... w -> out_dim with about ``budget`` parameters."""
    hidden = num_layers - 2  # w x w layers
    # hidden*(w^2 + w) + (in_dim + 1) * w + w * out_dim + out_dim = budget
    a, b, c = hidden, hidden + in_dim + 1 + out_dim, out_dim - budget
    if a == 0:
        return max(1, round(-c / b))
    return max(1, round((-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)))


class FeatureFusionAdapter(nn.Module):
    """TOTEM's fusion module: ``adapter(main, sides) -> fused`` with main (B,C,h,w), sides [(B,C_k,h_k,w_k)].

    Side maps of another size are resampled (bilinear) to the main grid; side and main channels
    that differ from ``d_model`` are projected by 1x1 convolutions (as linear maps on the tokens).
    Defaults are the paper's module (about 5.78 M parameters for 256-d main and side features).
    """

    def __init__(
        self,
        main_dim: int | None = None,
        side_dims: Sequence[int] | None = None,
        *,
        config: AdapterConfig | None = None,
        **options: Any,
    ) -> None:
        """Build from ``config``, or from ``main_dim``, ``side_dims`` and any other :class:`AdapterConfig` field."""
        super().__init__()
        if config is None:
            if main_dim is None:
                raise TypeError("FeatureFusionAdapter needs main_dim (the tracker's feature channels) or config=")
            valid = {f.name for f in fields(AdapterConfig)} - {"main_dim", "side_dims", "version"}
            unknown = sorted(set(options) - valid)
            if unknown:
                raise TypeError(
                    f"unknown adapter option(s) {unknown}; the options are AdapterConfig's: {sorted(valid)}"
                )
            extra = {} if side_dims is None else {"side_dims": tuple(side_dims)}
            config = AdapterConfig(main_dim=main_dim, **extra, **options)
        elif main_dim is not None or side_dims is not None or options:
            raise TypeError("give either config= or main_dim/side_dims/options, not both")
        self.config = cfg = config
        d_model = cfg.d_model
        self.main_in = nn.Linear(cfg.main_dim, d_model) if cfg.main_dim != d_model else None
        self.side_in = nn.ModuleList(nn.Linear(c, d_model) if c != d_model else nn.Identity() for c in cfg.side_dims)
        transformer = cfg.fusion == "transformer"
        self.query = nn.Parameter(torch.empty(1, d_model)) if cfg.use_query and transformer else None
        if transformer:
            self.encoder = nn.ModuleList(
                FusionEncoderLayer(d_model, cfg.nhead, cfg.dim_feedforward, cfg.dropout) for _ in range(cfg.num_layers)
            )
            self.ffn = None
        else:
            budget = encoder_parameter_count(d_model, cfg.num_layers, cfg.dim_feedforward, cfg.use_query)
            in_dim = (1 + len(cfg.side_dims)) * d_model
            width = matched_ffn_width(in_dim, d_model, cfg.ffn_layers, budget)
            self.encoder = None
            self.ffn = FusionMLP(in_dim, width, d_model, cfg.ffn_layers, cfg.dropout)
        if cfg.projection == "mlp":
            self.phi = nn.Sequential(
                nn.Linear(d_model, cfg.projection_dim),
                nn.ReLU(inplace=True),
                nn.Linear(cfg.projection_dim, cfg.main_dim),
            )
        else:
            self.phi = None
        # The gated residual's gate: per pixel, an MLP over the input tokens (main and side streams) to one value.
        inputs = (1 + len(cfg.side_dims)) * d_model
        self.gate = (
            nn.Sequential(nn.Linear(inputs, d_model), nn.ReLU(inplace=True), nn.Linear(d_model, 1))
            if cfg.residual == "gated"
            else None
        )
        if cfg.out_norm == "l2":
            self.out_norm = InstanceL2Norm(scale=cfg.l2_norm_scale)
        elif cfg.out_norm == "instance":
            self.out_norm = nn.InstanceNorm2d(cfg.main_dim)
        else:
            self.out_norm = nn.Identity()
        self.reset_parameters()

    @classmethod
    def for_tracker(cls, tracker: str | TrackerBinding, side: nn.Module | Sequence[nn.Module], **options: Any):
        """An adapter sized for a tracker binding and side branches: ``main_dim`` and the output norm from the
        binding (``adapter_defaults``), ``side_dims`` from the branches' ``feature_info``; ``options`` override."""
        from .branch import side_dims
        from .registry import resolve_binding

        return cls(side_dims=side_dims(side), **{**resolve_binding(tracker).adapter_defaults(), **options})

    @classmethod
    def from_config(cls, config: AdapterConfig) -> FeatureFusionAdapter:
        """The adapter ``config`` describes (a copy of it: side_only may change during training)."""
        return cls(config=AdapterConfig.from_dict(config.to_dict()))

    @property
    def side_only(self) -> bool:
        """Step-1 mode: the first side stream stands in for the main features."""
        return self.config.side_only

    @side_only.setter
    def side_only(self, value: bool) -> None:
        self.config.side_only = bool(value)

    def reset_parameters(self) -> None:
        """Xavier-uniform weights, zero biases, unit LayerNorms (as DETR/ToMP initialise transformers)."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                nn.init.zeros_(module.bias)
            elif isinstance(module, nn.LayerNorm):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)
        if self.query is not None:
            nn.init.xavier_uniform_(self.query)
        if self.config.residual != "none":  # the fused features start as the frozen ones
            nn.init.zeros_(self.phi[2].weight)
            nn.init.zeros_(self.phi[2].bias)

    def flops(self, height: int, width: int) -> int:
        """Multiply-add FLOPs (2 per MAC) the module must do for one image on a height x width grid."""
        cfg = self.config
        d, tokens = cfg.d_model, cfg.num_tokens
        macs = sum(m.in_features * m.out_features for m in self.side_in if isinstance(m, nn.Linear))
        if self.main_in is not None and not cfg.side_only:
            macs += cfg.main_dim * d
        if self.encoder is not None:
            full_layer = tokens * (4 * d * d + 2 * d * cfg.dim_feedforward) + 2 * tokens * tokens * d
            last_layer = tokens * 2 * d * d + 2 * d * d + 2 * tokens * d + 2 * d * cfg.dim_feedforward
            macs += (cfg.num_layers - 1) * full_layer + last_layer
        else:
            macs += sum(layer.in_features * layer.out_features for layer in self.ffn.layers)
        if self.phi is not None:
            macs += d * cfg.projection_dim + cfg.projection_dim * cfg.main_dim
        if self.gate is not None:
            macs += self.gate[0].in_features * d + d
        return 2 * macs * height * width

    def forward(self, main: torch.Tensor, sides: Sequence[torch.Tensor]) -> torch.Tensor:
        """Fuse main (B,C,h,w) with the side maps and return features in the main space (B,C,h,w)."""
        cfg = self.config
        self._check_inputs(main, sides)
        batch, _, height, width = main.shape
        num_pixels = batch * height * width
        # Tokens in the dtype the layers compute in: autocast's when it is on, else the weights'.
        dtype = compute_dtype(self._weight())
        side_tokens = [
            proj(self._to_tokens(self._resample(side, height, width)).to(dtype)).to(dtype)
            for side, proj in zip(sides, self.side_in)
        ]
        if cfg.side_only:
            main_tokens = side_tokens[0]
        else:
            main_tokens = self._to_tokens(main).to(dtype)
            if self.main_in is not None:
                main_tokens = self.main_in(main_tokens).to(dtype)
        tokens = [main_tokens, *side_tokens]
        gate = torch.sigmoid(self.gate(torch.cat(tokens, dim=1))) if self.gate is not None else None
        if self.query is not None:
            tokens.append(self.query.to(dtype).expand(num_pixels, -1))
        block = torch.stack(tokens)
        read_index = block.shape[0] - 1 if self.query is not None else 0
        if self.encoder is not None:
            for layer in self.encoder[:-1]:
                block = layer(block)
            out = self.encoder[-1](block, read_only=read_index)
        else:
            out = self.ffn(block)
        if self.phi is not None:
            if out.dtype == torch.bfloat16:
                first, last = self.phi[0], self.phi[2]
                out = linear(linear(out, first.weight, first.bias, relu=True), last.weight, last.bias)
            else:
                out = self.phi(out)
        # The output norm sums over a whole map: float32 (or main's wider dtype) at least, then main's dtype.
        wide = torch.promote_types(main.dtype, torch.float32)
        fused = out.view(batch, height, width, cfg.main_dim).permute(0, 3, 1, 2).to(wide)
        if cfg.residual != "none":  # the frozen features themselves (also in step 1) plus the (gated) change
            if gate is not None:
                fused = fused * gate.view(batch, height, width, 1).permute(0, 3, 1, 2).to(wide)
            fused = main.to(wide) + fused
        return self.out_norm(fused.contiguous()).to(main.dtype)

    def _weight(self) -> torch.Tensor:
        """A matrix-multiply weight: its dtype is the one the adapter computes in outside autocast."""
        return next(m.weight for m in self.modules() if isinstance(m, nn.Linear))

    @staticmethod
    def _to_tokens(feature_map: torch.Tensor) -> torch.Tensor:
        return feature_map.permute(0, 2, 3, 1).reshape(-1, feature_map.shape[1])

    @staticmethod
    def _resample(side: torch.Tensor, height: int, width: int) -> torch.Tensor:
        if side.shape[-2:] == (height, width):  # export graphs resample themselves: see export.AdapterGraph
            return side
        return kornia.geometry.transform.resize(side, (height, width), interpolation="bilinear", align_corners=False)

    def _check_inputs(self, main: torch.Tensor, sides: Sequence[torch.Tensor]) -> None:
        cfg = self.config
        if not isinstance(main, torch.Tensor) or main.dim() != 4:
            raise FusionAdapterError(f"main features must be a (B,C,h,w) tensor, got {_describe(main)}")
        if main.shape[1] != cfg.main_dim:
            raise FusionAdapterError(
                f"main features have {main.shape[1]} channels but the adapter was built for main_dim={cfg.main_dim}; "
                f"build it with main_dim={main.shape[1]} or hook the feature module it was made for"
            )
        if isinstance(sides, torch.Tensor) or not isinstance(sides, Sequence):
            raise TypeError(f"sides must be a list of (B,C,h,w) tensors, one per side stream; got {_describe(sides)}")
        if len(sides) != len(cfg.side_dims):
            raise FusionAdapterError(
                f"the adapter expects {len(cfg.side_dims)} side stream(s) with channels {cfg.side_dims} "
                f"but got {len(sides)}; give one map per stream or rebuild with side_dims of the branches you use"
            )
        for k, (side, channels) in enumerate(zip(sides, cfg.side_dims)):
            if not isinstance(side, torch.Tensor) or side.dim() != 4 or min(side.shape[-2:], default=0) <= 0:
                raise FusionAdapterError(
                    f"side stream {k} must be a non-empty (B,C,h,w) map to resample, got {_describe(side)}"
                )
            if side.shape[0] != main.shape[0]:
                raise FusionAdapterError(
                    f"side stream {k} has batch {side.shape[0]} but the main features have batch {main.shape[0]}: "
                    "each side map must come from the same images as the main features"
                )
            if side.shape[1] != channels:
                raise FusionAdapterError(
                    f"side stream {k} has {side.shape[1]} channels but the adapter expects {channels}; "
                    f"rebuild with side_dims={tuple(s.shape[1] for s in sides)}"
                )


def _describe(value: object) -> str:
    if isinstance(value, torch.Tensor):
        return f"tensor of shape {tuple(value.shape)}"
    return type(value).__name__

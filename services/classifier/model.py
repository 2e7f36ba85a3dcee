"""The FLO goal-classifier networks (paper Appendix A) and their image preprocessing.

Both nets map uint8 RGB images to two logits (not-goal, goal). They are ordinary ``nn.Module``s; MAML
treats their parameters as a plain ``dict[str, Tensor]`` and runs them with
``torch.func.functional_call``, so nothing here knows about adaptation.

- ``arch="sim"`` (rope, nav): 3 conv layers of 16 3x3 filters, stride 2, each followed by layer norm and ReLU,
  flattened, then three fully connected layers of 50 units with ReLU and a linear 2-way output.
- ``arch="arrange"``: 3 conv layers of 32 filters with layer norm and ReLU, a spatial soft-argmax
  (expected x, y per channel, no temperature), one fully connected layer of 50 units with ReLU and a
  linear 2-way output.
- ``arch="arrange"`` with ``pairs=N``: beside the soft-argmax points, a relation head (``PairHead``) over
  every pair of cells of the last feature map.

"Layer norm" after a conv is TF's ``layer_norm`` over (C, H, W) with per-channel scale and shift, which is
``F.group_norm`` with one group. Inputs are standardised per image and channel first (not in the paper;
``standardize_images`` says why).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from common.domains import IMAGE_SIZE

Params = dict[str, Tensor]

ARCHS = ("sim", "arrange")
DOMAIN_ARCH = {"rope": "sim", "nav": "sim", "arrange": "arrange"}


@dataclass(frozen=True)
class NetConfig:
    """Architecture of a goal classifier."""

    arch: str = "sim"
    """'sim' (flatten + 3 FC; rope, nav) or 'arrange' (spatial soft-argmax + 1 FC)."""
    filters: int = 16
    """Filters in each of the three conv layers (paper: 16 simulated, 32 arrangement)."""
    fc: tuple[int, ...] = field(default=(50, 50, 50))
    """Hidden fully connected widths before the linear 2-way output."""
    image_size: int = IMAGE_SIZE
    """Square input size in pixels."""
    standardize: str = "channel"
    """'channel': each image's channels are shifted to zero mean and scaled to unit std before the first conv;
    'none': raw [0, 1] inputs. See ``standardize_images``."""
    strides: tuple[int, ...] = (2, 2, 2)
    """Stride of each of the three conv layers (paper: 2, 2, 2; a final 1 doubles the soft-argmax grid)."""
    fc_norm: bool = False
    """Layer norm before each hidden FC layer's ReLU (the authors' real-robot code; not in the paper's text)."""
    presence: bool = False
    """'arrange' only: next to each channel's soft-argmax point, its peak activation, so the head can tell
    which detectors saw something (a point alone is the same whether or not its object is in view)."""
    peaks: int = 0
    """'arrange' only: 0 reads one soft-argmax point per channel. N > 0 reads each channel's N strongest
    peaks instead (``soft_argmax_peaks``): a point and a mass each, so two objects of one colour give two
    points where one expected position lands between them."""
    pairs: int = 0
    """'arrange' only: N > 0 adds, beside the soft-argmax points, a relation head of width N over every
    ordered pair of cells of the last feature map (``PairHead``): a pair fires on its own two cells, so a
    second object of a colour adds pairs where the colour's one point moves to the midpoint."""
    pairs_pool: str = "mean"
    """How ``PairHead`` pools its pairs: 'mean' or 'max' (each unit its strongest pair)."""
    window: float = 0.0
    """'arrange' only: > 0 takes each channel's soft-argmax inside a Gaussian window of this width (sigma, in
    cells of the last feature map) around its strongest cell (``windowed_soft_argmax``), so that an object far
    from the one a channel sees best does not pull its point; 0: over the whole map."""
    centre: float = 0.0
    """> 0: the net sees each image as its object's silhouette (``centre_silhouette``), moved so that its
    centre of mass lies at the image's centre and magnified this many times about it: a goal that is a
    shape anywhere in any colour (rope) then reads the shape alone. 0: the image as it is."""
    view_mask: bool = False
    """With ``centre``: the third channel shows where the camera's view was (1 inside it, 0 beyond), moved and
    magnified as the silhouette is, so a rope cut by the view's edge touches the mask's edge: the silhouette
    alone shows such a rope as a shorter one, which CEM finds passes for a goal."""

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> NetConfig:
        """From a checkpoint's JSON. Fields missing there take the value older checkpoints were trained with."""
        doc = {"standardize": "none", **doc}
        for name in ("fc", "strides"):
            if name in doc:
                doc[name] = tuple(doc[name])
        return cls(**doc)

    @staticmethod
    def for_domain(domain: str) -> NetConfig:
        """Appendix A's net for a domain."""
        arch = DOMAIN_ARCH[domain]
        if arch == "arrange":
            return NetConfig(arch="arrange", filters=32, fc=(50,))
        return NetConfig(arch="sim", filters=16, fc=(50, 50, 50))


STANDARDIZE = ("channel", "none")
STD_EPS = 0.05  # in [0, 1] pixel units: a flat image maps to zeros instead of amplified noise


def standardize_images(x: Tensor) -> Tensor:
    """Per image and channel: subtract the mean, divide by the std (+ STD_EPS).

    Why: in these scenes the object of interest covers a few percent of the pixels, so raw inputs of
    different images differ by ~0.05 on average and a fresh net's outputs barely vary between images.
    Meta-training then settles at predicting 0.5 for every query (loss ln 2) and stays there: on the rope
    data it did not leave that plateau in 1,000 iterations, nor with the authors' inner step size, Xavier
    initialisation, or the soft-argmax net. With per-channel standardisation it left it within ~150
    iterations (rope and nav). Standardising over all channels at once did not help. It also makes the
    classifier invariant to the brightness changes the augmentation simulates.
    """
    # The variance as a dot product of the centred pixels: torch.var_mean over the last two dims spends 6x as
    # long on a scoring batch, a quarter of all the classifier service's time (same values to ~1e-6).
    flat = x.flatten(-2)
    centred = flat - flat.mean(dim=-1, keepdim=True)
    var = torch.linalg.vecdot(centred, centred).unsqueeze(-1) / (flat.shape[-1] - 1)
    if torch.is_grad_enabled():
        return (centred / (var.sqrt() + STD_EPS)).view_as(x)
    return centred.div_(var.sqrt_().add_(STD_EPS)).view_as(x)


def centre_silhouette(x: Tensor, zoom: float, view_mask: bool = False) -> Tensor:
    """float [N,3,H,W] in [0, 1] -> [N,3,H,W]: how far each pixel's colour lies from the background's, the
    same in every channel, translated so that its centre of mass lies at the image's centre (to a fraction of
    a pixel, bilinearly) and magnified ``zoom`` times about it. With ``view_mask`` the third channel is
    instead the original view moved and magnified the same way (1 inside it, 0 beyond).

    The background is the median colour of the outermost ring of pixels, which on the rope table is mostly
    bare table. Colour and place then say nothing, so the few-shot goal is spent on the shape alone: a rope of
    0.55 m lies within 19 px of its centre of mass, so a zoom of 1.5 keeps it in view and gives each feature
    cell a finer part of it; the shipped rope net uses 2.0, which loses the ends of long shapes and still
    guides CEM better (docs/design-notes.md, "The rope's shape alone"). A pure function of the input with no
    parameters, so MAML's vmap runs it as is.
    """
    ring = torch.cat([x[..., 0, :], x[..., -1, :], x[..., 1:-1, 0], x[..., 1:-1, -1]], dim=-1)
    # The median: where a rope crosses the view's edge its pixels are part of the ring, and a mean would
    # tint the whole table, whose mass then drags the centre of mass toward the image's centre.
    background = ring.median(dim=-1).values[..., None, None]
    mass = (x - background).square().sum(dim=-3, keepdim=True).sqrt()  # [N,1,H,W]
    h, w = x.shape[-2:]
    # pixel centres in affine_grid's [-1, 1] coordinates (align_corners=False)
    ys = torch.linspace(-1.0 + 1.0 / h, 1.0 - 1.0 / h, h, dtype=x.dtype, device=x.device)
    xs = torch.linspace(-1.0 + 1.0 / w, 1.0 - 1.0 / w, w, dtype=x.dtype, device=x.device)
    total = mass.sum(dim=(-2, -1)).clamp_min(1e-6)  # [N,1]
    cx = (mass.sum(dim=-2) * xs).sum(dim=-1) / total
    cy = (mass.sum(dim=-1) * ys).sum(dim=-1) / total
    # grid_sample's grid by hand: affine_grid has no vmap batching rule
    grid_x = (xs / zoom)[None, None, :] + cx[..., None]  # [N,1,W]
    grid_y = (ys / zoom)[None, :, None] + cy[..., None]  # [N,H,1]
    grid = torch.stack(torch.broadcast_tensors(grid_x, grid_y), dim=-1)  # [N,H,W,2] of (x, y)
    moved = F.grid_sample(mass, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    if not view_mask:
        return moved.expand(-1, x.shape[-3], -1, -1)
    inside = F.grid_sample(
        torch.ones_like(mass), grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )
    return torch.cat([moved.expand(-1, x.shape[-3] - 1, -1, -1), inside], dim=-3)


def to_input(images: np.ndarray | Tensor) -> Tensor:
    """uint8 [N,H,W,3] images (numpy or torch) -> float32 [N,3,H,W] in [0, 1]."""
    if isinstance(images, Tensor):
        x = images.float().div(255.0) if images.dtype == torch.uint8 else images
    else:
        a = np.asarray(images)  # may be a read-only memory map: convert (one copy) before handing to torch
        x = torch.from_numpy(a.astype(np.float32) / np.float32(255.0) if a.dtype == np.uint8 else np.array(a))
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"expected images [N,H,W,3], got shape {tuple(x.shape)}")
    return x.permute(0, 3, 1, 2).contiguous()


class ConvLN(nn.Module):
    """3x3 conv, layer norm over (C,H,W) with per-channel affine, ReLU."""

    def __init__(self, c_in: int, c_out: int, stride: int = 2) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1)
        self.norm = nn.GroupNorm(1, c_out)

    def forward(self, x: Tensor) -> Tensor:
        # in place where nothing records the graph: on a scoring batch this output is the largest tensor
        return F.relu(self.norm(self.conv(x)), inplace=not torch.is_grad_enabled())


def spatial_soft_argmax(x: Tensor) -> Tensor:
    """[N,C,H,W] -> [N,2C]: per channel the softmax-weighted mean (x, y) position in [-1, 1]."""
    n, c, h, w = x.shape
    weights = torch.softmax(x.reshape(n, c, h * w), dim=-1).reshape(n, c, h, w)
    ys = torch.linspace(-1.0, 1.0, h, dtype=x.dtype, device=x.device)
    xs = torch.linspace(-1.0, 1.0, w, dtype=x.dtype, device=x.device)
    ex = (weights.sum(dim=2) * xs).sum(dim=-1)
    ey = (weights.sum(dim=3) * ys).sum(dim=-1)
    return torch.cat([ex, ey], dim=1)


PEAK_WINDOW_CELLS = 1.0
"""Width (sigma, in cells of the last feature map) of the window a peak's point is the soft-argmax in."""
PEAK_SUPPRESS_CELLS = 1
"""A further peak lies more than this many cells (in x or y) from every stronger one."""


def windowed_soft_argmax(x: Tensor, sigma: float) -> Tensor:
    """[N,C,H,W] -> [N,2C] as ``spatial_soft_argmax``, each channel's mean position taken inside a Gaussian
    window of width ``sigma`` cells around its strongest cell."""
    return soft_argmax_peaks(x, 1, sigma)[:, : 2 * x.shape[1]]


def soft_argmax_peaks(x: Tensor, peaks: int, sigma: float = PEAK_WINDOW_CELLS) -> Tensor:
    """[N,C,H,W] -> [N,3*peaks*C]: per channel its ``peaks`` strongest cells (each further one more than
    PEAK_SUPPRESS_CELLS from the ones before), and for each the softmax-weighted mean (x, y) in [-1, 1]
    inside a Gaussian window of ``sigma`` cells around it (PEAK_WINDOW_CELLS by default), then its mass: the
    share of the channel's softmax inside that window, in [0, 1] (two like objects about half each, a lone one near 1 and 0);
    features ordered [x of every point, y of every point, masses], channel-major within each.

    The cells are picked without a gradient; the points and masses carry one, so a point keeps the
    sub-cell precision of the plain soft-argmax. With raw activations in place of the masses (unbounded),
    meta-training stayed at chance for 590 iterations."""
    n, c, h, w = x.shape
    ys = torch.linspace(-1.0, 1.0, h, dtype=x.dtype, device=x.device)
    xs = torch.linspace(-1.0, 1.0, w, dtype=x.dtype, device=x.device)
    row = torch.arange(h, device=x.device).repeat_interleave(w)  # [H*W] cell row and column
    col = torch.arange(w, device=x.device).repeat(h)
    flat = x.reshape(n, c, h * w)
    spread = torch.softmax(flat, dim=-1)
    free = torch.ones_like(flat, dtype=torch.bool)
    px, py, mass = [], [], []
    for _ in range(peaks):
        cell = flat.detach().masked_fill(~free, float("-inf")).argmax(dim=-1)  # [N,C]
        r, q = row[cell], col[cell]
        dr, dq = row - r[..., None], col - q[..., None]  # [N,C,H*W] cells from the peak
        window = -(dr.to(x.dtype) ** 2 + dq.to(x.dtype) ** 2) / (2 * sigma**2)
        weights = torch.softmax(flat + window, dim=-1)
        px.append((weights * xs[col]).sum(dim=-1))
        py.append((weights * ys[row]).sum(dim=-1))
        mass.append((spread * window.exp()).sum(dim=-1))
        free = free & ((dr.abs() > PEAK_SUPPRESS_CELLS) | (dq.abs() > PEAK_SUPPRESS_CELLS))
    return torch.cat(px + py + mass, dim=1)


PAIR_POOLS = ("mean", "max")


class PairHead(nn.Module):
    """[N,C,S,S] -> [N,width]: a relation network over the S*S cells of a feature map.

    Each cell is its C features and its place: the cell's centre moved by up to half a cell, as its
    features say (the sub-cell precision a soft-argmax has and a grid of cells would lose). Every ordered
    pair (i, j) goes through relu(mix(relu(first(cell i) + second(cell j)))), and the pairs are pooled
    (mean or max). The first layer is split in two so that it is computed per cell, not per pair."""

    centres: Tensor

    def __init__(self, channels: int, width: int, side: int, pool: str = "mean") -> None:
        super().__init__()
        self.pool = pool
        self.offset = nn.Linear(channels, 2)
        self.first = nn.Linear(channels + 2, width)
        self.second = nn.Linear(channels + 2, width, bias=False)
        self.mix = nn.Linear(width, width)
        centres = torch.linspace(-1.0, 1.0, side)
        ys, xs = torch.meshgrid(centres, centres, indexing="ij")
        self.register_buffer("centres", torch.stack([xs.flatten(), ys.flatten()], dim=-1), persistent=False)
        self.half_cell = 1.0 / max(side - 1, 1)

    def forward(self, h: Tensor) -> Tensor:
        cells = h.flatten(2).transpose(1, 2)  # [N, S*S, C]
        place = self.centres.to(h.dtype) + self.half_cell * torch.tanh(self.offset(cells))
        cells = torch.cat([cells, place], dim=-1)
        pair = F.relu(self.first(cells)[:, :, None, :] + self.second(cells)[:, None, :, :])  # [N, P, P, W]
        pair = F.relu(self.mix(pair)).flatten(1, 2)
        return pair.amax(dim=1) if self.pool == "max" else pair.mean(dim=1)


class GoalNet(nn.Module):
    """uint8-derived float images [N,3,H,W] -> logits [N,2] (column 1 = goal)."""

    def __init__(self, config: NetConfig) -> None:
        super().__init__()
        if config.arch not in ARCHS:
            raise ValueError(f"unknown arch {config.arch!r}; expected one of {ARCHS}")
        if config.standardize not in STANDARDIZE:
            raise ValueError(f"unknown standardize {config.standardize!r}; expected one of {STANDARDIZE}")
        self.config = config
        if len(config.strides) != 3 or not all(st in (1, 2) for st in config.strides):
            raise ValueError(f"strides must be three of 1 or 2, got {config.strides}")
        if (config.presence or config.peaks) and config.arch != "arrange":
            raise ValueError("presence and peak features need the soft-argmax ('arrange') arch")
        if config.window < 0 or (config.window and (config.arch != "arrange" or config.peaks)):
            raise ValueError(
                "window is 0 or more, for the 'arrange' arch, and not with peaks (they have theirs)"
            )
        if config.centre < 0:
            raise ValueError(f"centre is a zoom above 0, or 0 for the image as it is; got {config.centre}")
        if config.view_mask and not config.centre:
            raise ValueError("view_mask is a channel of the centred silhouette: it needs centre > 0")
        if config.peaks < 0 or (config.peaks and config.presence):
            raise ValueError("peaks is 0 or more, and peaks carry their own masses: not with presence")
        if config.pairs < 0 or (
            config.pairs and (config.arch != "arrange" or config.presence or config.peaks)
        ):
            raise ValueError("pairs is 0 or more, for the 'arrange' arch, and not with presence or peaks")
        f = config.filters
        a, b, c = config.strides
        self.convs = nn.Sequential(ConvLN(3, f, a), ConvLN(f, f, b), ConvLN(f, f, c))
        side = config.image_size
        for stride in config.strides:
            side = (side + stride - 1) // stride
        if config.pairs_pool not in PAIR_POOLS:
            raise ValueError(f"unknown pairs_pool {config.pairs_pool!r}; expected one of {PAIR_POOLS}")
        self.pairs = PairHead(f, config.pairs, side, config.pairs_pool) if config.pairs else None
        if config.arch == "sim":
            width = f * side * side
        elif config.peaks:
            width = 3 * config.peaks * f
        else:
            width = (3 if config.presence else 2) * f + config.pairs
        layers: list[nn.Module] = []
        for hidden in config.fc:
            layers.append(nn.Linear(width, hidden))
            if config.fc_norm:
                layers.append(nn.LayerNorm(hidden))
            layers.append(nn.ReLU())
            width = hidden
        layers.append(nn.Linear(width, 2))
        self.head = nn.Sequential(*layers)

    @property
    def first_conv(self) -> nn.Conv2d:
        block = self.convs[0]
        assert isinstance(block, ConvLN)
        return block.conv

    def prepare(self, x: Tensor) -> Tensor:
        """The input transform ``forward`` applies; done once up front by callers that reuse an input."""
        if self.config.centre > 0:
            x = centre_silhouette(x, self.config.centre, self.config.view_mask)
        return standardize_images(x) if self.config.standardize == "channel" else x

    def forward(self, x: Tensor, prepared: bool = False, features_only: bool = False) -> Tensor:
        """Logits [N, 2]; with ``features_only``, what the conv layers hand the head."""
        if not prepared:
            x = self.prepare(x)
        h = self.convs(x)
        if self.config.arch == "sim":
            features = h.flatten(1)
        elif self.config.peaks:
            features = soft_argmax_peaks(h, self.config.peaks)
        else:
            window = self.config.window
            features = windowed_soft_argmax(h, window) if window > 0 else spatial_soft_argmax(h)
            if self.config.presence:
                features = torch.cat([features, h.amax(dim=(-2, -1))], dim=1)
            if self.pairs is not None:
                features = torch.cat([features, self.pairs(h)], dim=1)
        return features if features_only else self.head(features)


def build(config: NetConfig, seed: int = 0, vgg_path: str | Path | None = None) -> GoalNet:
    """A freshly initialised net; its first conv optionally from VGG-16 (see ``load_vgg_conv1``)."""
    gen_state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    try:
        net = GoalNet(config)
    finally:
        torch.random.set_rng_state(gen_state)
    if vgg_path is not None:
        weight, bias = load_vgg_conv1(vgg_path, config.filters)
        conv = net.first_conv
        with torch.no_grad():
            conv.weight.copy_(weight)
            if bias is not None and conv.bias is not None:
                conv.bias.copy_(bias)
    return net


def load_vgg_conv1(path: str | Path, filters: int) -> tuple[Tensor, Tensor | None]:
    """First ``filters`` filters of VGG-16's conv1 from a local ``.safetensors`` or ``.npz`` file.

    Nothing is downloaded: point this at a file you have. The weight is the one tensor of shape
    [64,3,3,3] (PyTorch layout, e.g. torchvision's ``features.0.weight``) or [3,3,3,64] (TF/Keras layout,
    transposed here). A bias of shape [64] is taken from the weight's name with ``weight`` replaced by
    ``bias``, when present. VGG expects mean-subtracted inputs; ours are standardised per image (or
    in [0, 1] with ``standardize="none"``), and the layer norm right after conv1 removes the scale, so the
    filters are used as they are.
    """
    path = Path(path)
    if path.suffix == ".safetensors":
        from safetensors.numpy import load_file

        arrays = load_file(str(path))
    elif path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    else:
        raise ValueError(f"VGG weights must be .safetensors or .npz, got {path}")
    candidates = [k for k, a in arrays.items() if a.shape in ((64, 3, 3, 3), (3, 3, 3, 64))]
    if len(candidates) != 1:
        raise ValueError(f"{path}: expected one [64,3,3,3] conv1 tensor, found {candidates}")
    key = candidates[0]
    w = np.asarray(arrays[key], dtype=np.float32)
    if w.shape == (3, 3, 3, 64):
        w = w.transpose(3, 2, 0, 1)
    if w.shape != (64, 3, 3, 3):
        raise ValueError(f"{path}:{key} has shape {w.shape}, expected [64,3,3,3]")
    if filters > 64:
        raise ValueError(f"VGG-16 conv1 has 64 filters, {filters} requested")
    bias_key = key[: -len("weight")] + "bias" if key.endswith("weight") else None
    bias = arrays.get(bias_key) if bias_key else None
    b = torch.from_numpy(np.asarray(bias, dtype=np.float32)[:filters].copy()) if bias is not None else None
    return torch.from_numpy(w[:filters].copy()), b


def params_of(net: nn.Module) -> Params:
    """The net's parameters as a name -> tensor dict (the form MAML works on)."""
    return {k: v for k, v in net.named_parameters()}

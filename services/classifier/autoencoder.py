"""The latent-distance baseline's autoencoder (paper Appendix A) and its training.

Encoder: 3 conv layers of 3x3 filters with 64, 32, 16 channels (stride 2, then 1, 1; ReLU), flattened, then
fully connected 200, 100, 50 (ReLU between, the 50-d code linear). Decoder: fully connected 100, 200 and
a sigmoid output of 32x32x3, the input downsampled 2x (the paper's reconstruction target). Trained with
Adam on mean squared error over every image of the meta-training split.
"""

from __future__ import annotations

import threading
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from common.dataset import Dataset
from services.classifier.checkpoint import load_tensors, save_tensors
from services.classifier.model import to_input

AE_FORMAT = "flo-autoencoder"
CODE = 50
"""Size of the latent code."""


class Autoencoder(nn.Module):
    def __init__(self, image_size: int = 64) -> None:
        super().__init__()
        self.image_size = image_size
        self.target_size = image_size // 2
        side = (image_size + 1) // 2
        self.encoder = nn.Sequential(
            nn.Conv2d(3, 64, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(64, 32, 3, stride=1, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 16, 3, stride=1, padding=1),
            nn.ReLU(),
            nn.Flatten(),
            nn.Linear(16 * side * side, 200),
            nn.ReLU(),
            nn.Linear(200, 100),
            nn.ReLU(),
            nn.Linear(100, CODE),
        )
        self.decoder = nn.Sequential(
            nn.Linear(CODE, 100),
            nn.ReLU(),
            nn.Linear(100, 200),
            nn.ReLU(),
            nn.Linear(200, 3 * self.target_size * self.target_size),
            nn.Sigmoid(),
        )

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        z = self.encoder(x)
        recon = self.decoder(z).reshape(-1, 3, self.target_size, self.target_size)
        return z, recon

    def target(self, x: Tensor) -> Tensor:
        return F.avg_pool2d(x, 2)


def encode(ae: Autoencoder, images: np.ndarray) -> np.ndarray:
    """Codes (float32 [N,CODE]) of uint8 images [N,H,W,3], 256 at a time."""
    out = []
    with torch.inference_mode():
        for i in range(0, len(images), 256):
            out.append(ae.encoder(to_input(images[i : i + 256])).numpy())
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0, CODE), np.float32)


def reconstruction_mse(ae: Autoencoder, images: np.ndarray) -> float:
    """Mean squared reconstruction error of uint8 images (against the 2x downsampled target)."""
    with torch.inference_mode():
        x = to_input(images)
        return float(F.mse_loss(ae(x)[1], ae.target(x)))


@dataclass(frozen=True)
class AEConfig:
    """Autoencoder training settings."""

    iterations: int = 5_000
    """Adam steps (``flo train-ae rope``: about 19 min on 2 threads)."""
    batch_size: int = 64
    """Images per step."""
    lr: float = 1e-3
    """Adam learning rate."""
    seed: int = 0
    """Initialisation and sampling seed."""
    log_every: int = 100
    """Steps between TensorBoard scalars."""
    num_threads: int = 1
    """torch intra-op threads (the machines are shared)."""


def training_images(ds: Dataset) -> np.ndarray:
    """Indices of every image of the train split: its tasks' positives and negatives and its pool."""
    parts = [ds.pool("train")] + [np.concatenate([t.positives, t.negatives]) for t in ds.tasks("train")]
    return np.unique(np.concatenate(parts).astype(np.int64))


def train_autoencoder(
    dataset_dir: str | Path,
    out: str | Path,
    config: AEConfig = AEConfig(),
    stop_event: threading.Event | None = None,
    progress: bool = True,
) -> Path:
    """Train on the meta-training split's images; writes ``out`` (safetensors + JSON) and returns it."""
    torch.set_num_threads(config.num_threads)
    ds = Dataset.open(dataset_dir)
    idx = training_images(ds)
    if len(idx) == 0:
        raise ValueError(f"{dataset_dir}: the train split has no images")
    torch.manual_seed(config.seed)
    ae = Autoencoder(image_size=int(ds.images.shape[1]))
    opt = torch.optim.Adam(ae.parameters(), lr=config.lr)
    rng = np.random.default_rng(config.seed)
    out = Path(out)
    writer = SummaryWriter(str(out.parent / f"{out.stem}-tb"))
    loss_value = float("nan")
    done = 0
    try:
        for it in tqdm(range(config.iterations), desc="autoencoder", disable=not progress):
            if stop_event is not None and stop_event.is_set():
                break
            pick = np.sort(rng.choice(idx, min(config.batch_size, len(idx)), replace=False))
            x = to_input(np.asarray(ds.images[pick]))
            _, recon = ae(x)
            loss = F.mse_loss(recon, ae.target(x))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            loss_value = loss.item()
            done = it + 1
            if it % config.log_every == 0:
                writer.add_scalar("ae/mse", loss_value, it)
    finally:
        writer.close()
    meta = {
        "image_size": ae.image_size,
        "dataset_version": ds.version,
        "domain": ds.domain,
        "iterations": done,
        "final_mse": loss_value,
        "config": asdict(config),
    }
    return save_tensors(out, dict(ae.state_dict()), meta, kind=AE_FORMAT)


def load_autoencoder(path: str | Path) -> tuple[Autoencoder, dict[str, object]]:
    tensors, meta = load_tensors(path, kind=AE_FORMAT)
    ae = Autoencoder(image_size=int(meta["image_size"]))
    ae.load_state_dict(tensors)
    ae.eval().requires_grad_(False)
    return ae, meta

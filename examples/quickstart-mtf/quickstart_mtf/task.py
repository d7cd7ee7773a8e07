"""The learning task: a small CNN and synthetic 4-class images, skewed differently on every robot.

Nothing is downloaded. Each image is noise with one bright square whose corner says its class, so a
few epochs learn it. Robot ``p`` draws its class mix from a Dirichlet distribution seeded by ``p``:
robots differ in size and in how many classes they hold, which is what MTF-Grasp ranks them by.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, TensorDataset

NUM_CLASSES = 4
IMAGE_SIZE = 12

# Two cores run several simulated robots at once: one thread each avoids oversubscription.
torch.set_num_threads(1)


class Net(nn.Module):
    """Two convolutions and a linear head on the 3x3 map (about 800 parameters).

    No global pooling: the class is where the square is, so the head needs the map's layout.
    """

    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(1, 6, kernel_size=3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(6, 8, kernel_size=3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
        )
        self.head = nn.Linear(8 * (IMAGE_SIZE // 4) ** 2, NUM_CLASSES)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x).flatten(1))


def make_images(labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Noisy images with a bright 4x4 square in the corner that ``labels`` names."""
    images = rng.normal(0.0, 0.3, size=(len(labels), 1, IMAGE_SIZE, IMAGE_SIZE)).astype(np.float32)
    far = IMAGE_SIZE - 4
    corners = [(0, 0), (0, far), (far, 0), (far, far)]
    for image, label in zip(images, labels, strict=True):
        row, col = corners[label]
        image[0, row:row + 4, col:col + 4] += 1.0
    return images


def partition_labels(partition_id: int) -> np.ndarray:
    """The labels robot ``partition_id`` holds: 40-160 samples with a Dirichlet(0.5) class mix."""
    rng = np.random.default_rng(1000 + partition_id)
    size = int(rng.integers(40, 161))
    counts = rng.multinomial(size, rng.dirichlet(np.full(NUM_CLASSES, 0.5)))
    return np.repeat(np.arange(NUM_CLASSES), counts)


def label_counts(partition_id: int) -> list[int]:
    """Training samples per class on robot ``partition_id`` (what its DDS is computed from)."""
    labels = partition_labels(partition_id)
    train = labels[_train_rows(len(labels), partition_id)]
    return np.bincount(train, minlength=NUM_CLASSES).tolist()


def _train_rows(size: int, partition_id: int) -> np.ndarray:
    """The 80 % of a robot's rows it trains on (the rest is its local test set)."""
    order = np.random.default_rng(2000 + partition_id).permutation(size)
    return np.sort(order[: int(0.8 * size)])


def _loader(labels: np.ndarray, rng: np.random.Generator, batch_size: int, shuffle: bool) -> DataLoader:
    images = make_images(labels, rng)
    dataset = TensorDataset(torch.from_numpy(images), torch.from_numpy(labels.astype(np.int64)))
    return DataLoader(dataset, batch_size=batch_size, shuffle=shuffle,
                      generator=torch.Generator().manual_seed(0) if shuffle else None)


def load_data(partition_id: int, batch_size: int) -> tuple[DataLoader, DataLoader]:
    """Robot ``partition_id``'s training and test loaders."""
    labels = partition_labels(partition_id)
    train = np.zeros(len(labels), dtype=bool)
    train[_train_rows(len(labels), partition_id)] = True
    rng = np.random.default_rng(3000 + partition_id)
    return (_loader(labels[train], rng, batch_size, shuffle=True),
            _loader(labels[~train], rng, batch_size, shuffle=False))


def load_centralized_dataset(batch_size: int = 64) -> DataLoader:
    """A balanced test set for the server (50 images per class)."""
    labels = np.repeat(np.arange(NUM_CLASSES), 50)
    return _loader(labels, np.random.default_rng(0), batch_size, shuffle=False)


def train(model: Net, loader: DataLoader, epochs: int, lr: float) -> tuple[float, int]:
    """Plain SGD for ``epochs`` epochs; return the mean training loss and the number of steps."""
    optimizer = torch.optim.SGD(model.parameters(), lr=lr)
    criterion = nn.CrossEntropyLoss()
    model.train()
    total, steps = 0.0, 0
    for _ in range(epochs):
        for images, labels in loader:
            optimizer.zero_grad()
            loss = criterion(model(images), labels)
            loss.backward()
            optimizer.step()
            total, steps = total + loss.item(), steps + 1
    return total / max(steps, 1), steps


def test(model: Net, loader: DataLoader) -> tuple[float, float]:
    """The mean loss and the accuracy of ``model`` on ``loader``."""
    criterion = nn.CrossEntropyLoss(reduction="sum")
    model.eval()
    loss, correct = 0.0, 0
    with torch.no_grad():
        for images, labels in loader:
            outputs = model(images)
            loss += criterion(outputs, labels).item()
            correct += int((outputs.argmax(1) == labels).sum())
    count = len(loader.dataset)
    return loss / count, correct / count

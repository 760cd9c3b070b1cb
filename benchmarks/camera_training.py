"""Training throughput on camera frames: the engine against a plain PyTorch loop, same run.

Both train the same network (``learning.models.vision``'s per-camera encoder + an MLP head,
batch 256, AdamW, MSE) on the same uint8 frames with the same random shift:

- **engine**: ``learning.algos.bc.train_bc`` (frames gathered as uint8 per batch, shifted
  in one gather, scaled per chunk of at most 4 MiB of activations - glibc page-faults a
  256-frame batch's 32 MiB activations in afresh on every pass - the convs in bfloat16 where
  the CPU has it natively (``learning.models.vision.CPU_BF16``); fused AdamW);
- **naive**: what a torchvision-style script does: a map-style ``Dataset`` whose
  ``__getitem__`` turns one frame into a float CHW tensor (``ToTensor``) and pads and crops
  it at random (``RandomCrop(padding, padding_mode="edge")``), a ``DataLoader`` (shuffle,
  default collate, ``num_workers=0``: the API, the worker and this share 2 cores), an
  ``nn.Module`` and ``torch.optim.AdamW``.

Prints frames/s of each by the process's CPU time (all its threads; other processes on a
shared box do not count) and by wall clock, their ratio, each loop's peak extra memory and
the load average before and after. ``--threads`` defaults to the worker's ``torch_threads``.

    python benchmarks/camera_training.py [--frames 2000] [--steps 30] [--side 64] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from learning.algos.bc import train_bc
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.models.vision import CPU_BF16, ImageEncoder
from learning.runtime import configure_torch
from learning.train.config import TrainConfig

BATCH = 256
SHIFT = 4


def demos(frames: int, side: int) -> Demonstrations:
    rng = np.random.default_rng(0)
    return Demonstrations(
        observations=rng.normal(size=(frames, 6)).astype(np.float32),
        actions=rng.normal(size=(frames, 2)).astype(np.float32),
        episode_ids=np.repeat(np.arange(frames // 50), 50),
        action_spec=ActionSpec("continuous", dim=2),
        images={"top": rng.integers(0, 256, size=(frames, side, side, 3), dtype=np.uint8)},
    )


def engine(data: Demonstrations, steps: int) -> tuple[float, float]:
    """(CPU, wall) frames/s of ``train_bc``, preparation and its first step included."""
    config = TrainConfig.from_dict(
        {"max_steps": steps, "batch_size": BATCH, "val_split": 0.0, "random_shift": SHIFT}
    )
    cpu, wall = time.process_time(), time.perf_counter()
    train_bc(config, data)
    return steps * BATCH / (time.process_time() - cpu), steps * BATCH / (time.perf_counter() - wall)


class FrameDataset(torch.utils.data.Dataset):
    def __init__(self, data: Demonstrations) -> None:
        self.frames, self.state, self.actions = data.images["top"], data.observations, data.actions

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int):  # type: ignore[no-untyped-def]
        x = torch.from_numpy(self.frames[i]).permute(2, 0, 1).float().div(255)  # ToTensor
        x = nn.functional.pad(x[None], (SHIFT,) * 4, mode="replicate")[0]  # RandomCrop, edge
        top, left = np.random.randint(0, 2 * SHIFT + 1, size=2)
        x = x[:, top : top + self.frames.shape[1], left : left + self.frames.shape[2]]
        return x * 2 - 1, torch.from_numpy(self.state[i]), torch.from_numpy(self.actions[i])


class Net(nn.Module):
    def __init__(self, side: int) -> None:
        super().__init__()
        self.encoder = ImageEncoder((side, side, 3), "conv")
        self.head = nn.Sequential(
            nn.Linear(6 + self.encoder.output_dim, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(),
            nn.Linear(256, 2),
        )  # fmt: skip

    def forward(self, x: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([self.encoder.pool(self.encoder.trunk(x)), state], dim=1))


def naive(data: Demonstrations, steps: int, side: int) -> tuple[float, float]:
    """(CPU, wall) frames/s of the plain loop, its first step included."""
    cpu, wall = time.process_time(), time.perf_counter()
    loader = torch.utils.data.DataLoader(FrameDataset(data), batch_size=BATCH, shuffle=True, drop_last=True)
    net = Net(side)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    done = 0
    while done < steps:
        for x, state, y in loader:
            loss = nn.functional.mse_loss(net(x, state), y)
            opt.zero_grad()
            loss.backward()
            opt.step()
            done += 1
            if done == steps:
                break
    return steps * BATCH / (time.process_time() - cpu), steps * BATCH / (time.perf_counter() - wall)


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--side", type=int, default=64)
    parser.add_argument("--threads", type=int, default=1)  # app.config torch_threads
    args = parser.parse_args()
    configure_torch(args.threads)
    data = demos(args.frames, args.side)
    print(f"{args.frames} frames {args.side}x{args.side}x3, batch {BATCH}, {args.steps} steps, "
          f"{args.threads} threads; frame bytes {data.images['top'].nbytes / 2**20:.1f} MiB; "
          f"engine convs in {'bfloat16' if CPU_BF16 else 'float32'}; load {load()}")  # fmt: skip
    base = peak_mb()
    ours = engine(data, args.steps)
    ours_peak = peak_mb() - base
    theirs = naive(data, args.steps, args.side)
    theirs_peak = peak_mb() - base - ours_peak
    print(f"engine: {ours[0]:6.0f} frames/s CPU, {ours[1]:6.0f} wall; peak RSS +{ours_peak:.0f} MiB")
    more = max(theirs_peak, 0)
    print(f"naive : {theirs[0]:6.0f} frames/s CPU, {theirs[1]:6.0f} wall; peak RSS +{more:.0f} MiB more")
    ratio = f"{ours[0] / theirs[0]:.2f}x CPU, {ours[1] / theirs[1]:.2f}x wall"
    print(f"ratio : {ratio} (engine / naive); load after {load()}")


if __name__ == "__main__":
    main()

"""Video dataset ingest: throughput and peak memory of the service's chunked path against a naive one.

The dataset is a LeRobotDataset v3.0 ``.tar.gz`` (AV1 video, one camera, a 6-dim state,
2-dim actions) written by ``tests/lerobot_fixtures.py``. Each case runs in a fresh
subprocess so that peak-memory figures don't mix:

- ours: ``load_demonstrations`` (unpack member by member, decode frame by frame into a
  staging file, map it) + ``describe`` + ``warnings`` + ``save_canonical`` (block by block);
- naive: ``tarfile.extractall``, the parquet through pyarrow, every frame of every video
  decoded into a list and stacked into one array, then ``np.savez`` of everything.

Peak memory is the rise of the process's peak RSS (VmHWM, reset before the work) over its
RSS after imports. Throughput is decoded frame bytes (T x H x W x C) per second. Both cases
run once more with their data segment (RLIMIT_DATA: heap and private memory, not file maps)
capped below the decoded frames' size, standing in for a dataset larger than free memory.
Run: ``python benchmarks/ingest_video.py [--episodes 40 --length 300 --size 96]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

import numpy as np
from ingest import _reset_peak, _status_kib  # the peak-RSS probes of the state-data ingest benchmark

MB = 1_000_000


def build(work: Path, episodes: int, length: int, size: int) -> Path:
    from tests.lerobot_fixtures import archive, write_lerobot

    root = work / "dataset"
    write_lerobot(root, episodes=episodes, length=length, cameras={"top": (size, size, 3)},
                  codec="libsvtav1", episodes_per_file=10)  # fmt: skip
    return archive(root, work / "dataset.tar.gz", "tar.gz")


def ours(source: Path, work: Path) -> dict[str, float]:
    from learning.data.loading import load_demonstrations, save_canonical
    from learning.data.quality import describe, warnings

    start = time.perf_counter()
    demos, _ = load_demonstrations(source)
    loaded = time.perf_counter()
    describe(demos)
    warnings(demos)
    save_canonical(demos, work / "canonical.npz")
    return {"load": loaded - start, "describe+save": time.perf_counter() - loaded}


def naive(source: Path, work: Path) -> dict[str, float]:
    import av
    import pyarrow.parquet as pq

    start = time.perf_counter()
    root = work / "naive"
    with tarfile.open(source) as t:
        t.extractall(root, filter="data")
    root = root / "dataset"
    table = pq.read_table(sorted((root / "data").rglob("*.parquet")))
    state = np.asarray(table["observation.state"].to_pylist(), np.float32)
    actions = np.asarray(table["action"].to_pylist(), np.float32)
    frames = []
    for video in sorted((root / "videos").rglob("*.mp4")):
        with av.open(str(video)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            frames.extend(frame.to_ndarray(format="rgb24") for frame in container.decode(stream))
    images = np.stack(frames)
    np.savez(work / "naive.npz", observations=state, actions=actions, images_top=images,
             episode_ids=table["episode_index"].to_numpy())  # fmt: skip
    return {"total": time.perf_counter() - start}


def run_case(kind: str, source: Path, work: Path) -> dict:
    import av  # noqa: F401  (imports before the baseline, as in both cases)
    import pyarrow.parquet  # noqa: F401

    import learning.data.loading  # noqa: F401

    baseline = _status_kib("VmRSS")
    exact = _reset_peak()
    phases = {"ours": ours, "naive": naive}[kind](source, work)
    import resource

    peak = _status_kib("VmHWM") if exact else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"phases": phases, "peak_mb": (peak - baseline) * 1024 / MB, "exact_peak": exact}


def in_subprocess(kind: str, source: Path, work: Path, data_limit: int | None = None) -> dict:
    def limit() -> None:
        import resource

        if data_limit:
            resource.setrlimit(resource.RLIMIT_DATA, (data_limit, data_limit))

    command = [sys.executable, __file__, "--case", kind, str(source), str(work)]
    out = subprocess.run(command, check=data_limit is None, capture_output=True, text=True, preexec_fn=limit)
    if out.returncode:
        return {"failed": (out.stderr.strip().splitlines() or ["?"])[-1][:120]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(episodes: int, length: int, size: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        started = time.perf_counter()
        source = build(work, episodes, length, size)
        frames = episodes * length
        frame_mb = frames * size * size * 3 / MB
        archive_mb, written_s = source.stat().st_size / MB, time.perf_counter() - started
        print(f"ingest_video: LeRobotDataset v3.0 .tar.gz, AV1, {episodes} episodes x {length} frames of"
              f" {size}x{size}x3 = {frames} frames, {frame_mb:.0f} MB decoded; archive"
              f" {archive_mb:.1f} MB (written in {written_s:.0f} s)")  # fmt: skip
        mine = in_subprocess("ours", source, work)
        ref = in_subprocess("naive", source, work)
        (work / "canonical.npz").unlink(missing_ok=True)
        mine_s, ref_s = sum(mine["phases"].values()), sum(ref["phases"].values())
        print(f"{'':<7}{'seconds':>9}{'frames/s':>10}{'MB/s':>8}{'peak MB':>9}")
        for name, result, seconds in (("ours", mine, mine_s), ("naive", ref, ref_s)):
            print(f"{name:<7}{seconds:>9.2f}{frames / seconds:>10.0f}{frame_mb / seconds:>8.1f}"
                  f"{result['peak_mb']:>9.0f}")  # fmt: skip
        print(f"speed naive/ours time: {ref_s / mine_s:.2f}x; peak memory naive/ours:"
              f" {ref['peak_mb'] / max(mine['peak_mb'], 1e-9):.1f}x; ours per phase: "
              + ", ".join(f"{k} {v:.2f} s" for k, v in mine["phases"].items()))  # fmt: skip
        cap = int(0.75 * frames * size * size * 3)
        for name in ("ours", "naive"):
            result = in_subprocess(name, source, work, data_limit=cap)
            (work / "canonical.npz").unlink(missing_ok=True)
            outcome = f"failed: {result['failed']}" if "failed" in result else "ingested"
            print(f"with RLIMIT_DATA {cap / MB:.0f} MB (0.75x the decoded frames): {name} {outcome}")
        if not (mine["exact_peak"] and ref["exact_peak"]):
            print("(peak from ru_maxrss: /proc/self/clear_refs was not writable)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", choices=["ours", "naive"], help="internal: measure one case")
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--length", type=int, default=300)
    parser.add_argument("--size", type=int, default=96)
    parser.add_argument("paths", nargs="*", type=Path)
    args = parser.parse_args()
    if args.case:
        print(json.dumps(run_case(args.case, *args.paths)))
    else:
        main(args.episodes, args.length, args.size)

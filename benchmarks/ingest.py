"""Upload ingest throughput and peak memory: the service's path against a naive reference.

For .npz files of random demonstrations (10 MB and 200 MB float32, and 200 MB float64,
numpy's default), each case runs in a fresh subprocess so peak-memory figures don't mix:

- ours: the upload's streaming copy with sha256 in 1 MiB chunks, then
  ``load_demonstrations`` + ``describe`` + ``warnings`` + ``save_canonical``;
- naive: read the whole file into bytes, hash and store it, ``np.load(io.BytesIO(...))``,
  float64 conversions, whole-array checks and statistics, ``np.unique(axis=0)`` for
  duplicates, save.

Peak memory is the rise of the process's peak RSS (VmHWM, reset before the work) over its
RSS after imports. Run: ``python benchmarks/ingest.py``.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

import numpy as np

from learning.data.loading import load_demonstrations, save_canonical
from learning.data.quality import describe, warnings

OBS_DIM, ACT_DIM, EPISODE_LENGTH = 17, 6, 1000  # HalfCheetah-sized
ENV_ID = "HalfCheetah-v5"
CASES = [(10, "float32"), (200, "float32"), (200, "float64")]
"""(file size in MB, dtype of the float arrays in the file)."""
MB = 1_000_000


def write_dataset(path: Path, size_mb: int, dtype: str) -> None:
    """Random continuous demonstrations in the documented .npz layout, about size_mb large."""
    itemsize = np.dtype(dtype).itemsize
    row_bytes = (2 * OBS_DIM + ACT_DIM + 1) * itemsize + 2 + 8  # + terminals, truncations, ids
    rows = size_mb * MB // row_bytes
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((rows + 1, OBS_DIM), dtype=np.float32).astype(dtype)
    step = np.arange(rows) % EPISODE_LENGTH
    with open(path, "wb") as f:
        np.savez(
            f,
            observations=obs[:-1],
            next_observations=obs[1:],
            actions=rng.uniform(-1, 1, (rows, ACT_DIM)).astype(dtype),
            rewards=rng.standard_normal(rows, dtype=np.float32).astype(dtype),
            terminals=np.zeros(rows, bool),
            truncations=step == EPISODE_LENGTH - 1,
            episode_ids=np.arange(rows) // EPISODE_LENGTH,
        )


def streaming_copy(source: Path, target: Path) -> str:
    """What the upload handler does: copy in 1 MiB chunks while hashing."""
    digest = hashlib.sha256()
    with open(source, "rb") as src, open(target, "wb") as dst:
        while chunk := src.read(1 << 20):
            digest.update(chunk)
            dst.write(chunk)
    return digest.hexdigest()


def ours(source: Path, work: Path) -> dict[str, float]:
    phases = {}
    start = time.perf_counter()
    streaming_copy(source, work / "upload")
    phases["copy+sha256"] = time.perf_counter() - start
    demos, _ = load_demonstrations(work / "upload")
    phases["load"] = time.perf_counter() - start - sum(phases.values())
    describe(demos)
    warnings(demos, ENV_ID)
    phases["describe+warnings"] = time.perf_counter() - start - sum(phases.values())
    save_canonical(demos, work / "canonical.npz")
    phases["save"] = time.perf_counter() - start - sum(phases.values())
    return phases


def naive(source: Path, work: Path) -> dict[str, float]:
    start = time.perf_counter()
    data = source.read_bytes()
    hashlib.sha256(data).hexdigest()
    (work / "upload").write_bytes(data)
    npz = np.load(io.BytesIO(data), allow_pickle=False)
    arrays = {key: npz[key] for key in npz.files}
    obs = arrays["observations"].astype(np.float64)
    nxt = arrays["next_observations"].astype(np.float64)
    actions = arrays["actions"].astype(np.float64)
    rewards = arrays["rewards"].astype(np.float64)
    assert all(np.isfinite(a).all() for a in (obs, nxt, actions, rewards))
    ids = arrays["episode_ids"]
    returns = np.array([rewards[ids == k].sum() for k in np.unique(ids)])
    _ = returns.mean(), returns.std(), np.bincount(ids).mean()
    _ = np.flatnonzero(obs.std(axis=0) == 0)
    _ = len(np.unique(np.hstack([obs, actions]), axis=0))
    np.savez(
        work / "canonical.npz",
        observations=obs.astype(np.float32),
        next_observations=nxt.astype(np.float32),
        actions=actions.astype(np.float32),
        rewards=rewards.astype(np.float32),
        episode_ids=ids,
    )
    return {"total": time.perf_counter() - start}


# --- measuring one case in this process ------------------------------------------------------


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(field + ":"))


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # resets VmHWM to the current RSS
        return True
    except OSError:
        return False


def run_case(kind: str, source: Path, work: Path) -> dict:
    baseline = _status_kib("VmRSS")
    exact_peak = _reset_peak()
    phases = {"ours": ours, "naive": naive}[kind](source, work)
    import resource

    peak = _status_kib("VmHWM") if exact_peak else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"phases": phases, "peak_mb": (peak - baseline) * 1024 / MB, "exact_peak": exact_peak}


def array_bytes(demos) -> int:
    """Bytes of the arrays parsing returns: the floor for any parser's peak memory."""
    names = ("observations", "next_observations", "actions", "rewards", "terminals", "truncations")
    return demos.episode_ids.nbytes + sum(getattr(demos, name).nbytes for name in names)


def in_subprocess(kind: str, source: Path, work: Path) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, "--case", kind, str(source), str(work)],
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(out.stdout)


def main() -> None:
    print(f"ingest: .npz of random demonstrations (obs {OBS_DIM}, continuous act {ACT_DIM},")
    print(f"{EPISODE_LENGTH}-step episodes, next_observations, rewards, flags, episode_ids)")
    print("MB = 10^6 bytes; peak = rise of peak RSS in a fresh process; ratio = naive / ours")
    header = (
        f"{'case':<17}{'file MB':>8}{'arrays MB':>10} |{'ours MB/s':>10}{'peak MB':>9} |"
        f"{'naive MB/s':>11}{'peak MB':>9} |{'speed x':>8}{'memory x':>9}"
    )
    print(header)
    details = []
    with tempfile.TemporaryDirectory() as tmp:
        for size_mb, dtype in CASES:
            source = Path(tmp) / f"demos_{size_mb}_{dtype}.npz"
            write_dataset(source, size_mb, dtype)
            file_mb = source.stat().st_size / MB
            arrays_mb = array_bytes(load_demonstrations(source)[0]) / MB
            mine = in_subprocess("ours", source, Path(tmp))
            ref = in_subprocess("naive", source, Path(tmp))
            mine_s, ref_s = sum(mine["phases"].values()), sum(ref["phases"].values())
            print(
                f"{f'{size_mb} MB {dtype}':<17}{file_mb:>8.1f}{arrays_mb:>10.1f} |"
                f"{file_mb / mine_s:>10.0f}{mine['peak_mb']:>9.0f} |"
                f"{file_mb / ref_s:>11.0f}{ref['peak_mb']:>9.0f} |"
                f"{ref_s / mine_s:>8.1f}{ref['peak_mb'] / max(mine['peak_mb'], 1e-9):>9.1f}"
            )
            details.append((size_mb, dtype, mine, ref))
            source.unlink()
    print("ours, seconds per phase:")
    for size_mb, dtype, mine, ref in details:
        phases = ", ".join(f"{k} {v:.3f}" for k, v in mine["phases"].items())
        print(f"  {size_mb} MB {dtype}: {phases}; naive total {ref['phases']['total']:.3f}")
    if not all(m["exact_peak"] and r["exact_peak"] for *_, m, r in details):
        print("(peak from ru_maxrss: /proc/self/clear_refs was not writable)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", choices=["ours", "naive"], help="internal: measure one case")
    parser.add_argument("paths", nargs="*", type=Path)
    args = parser.parse_args()
    if args.case:
        print(json.dumps(run_case(args.case, *args.paths)))
    else:
        main()

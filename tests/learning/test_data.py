"""Dataset parsing and validation, on real files of every format."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from learning.data import formats
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.data.detect import detect_format
from learning.data.formats import DataError
from learning.data.loading import (
    demonstrations_from_episodes,
    load_demonstrations,
    save_canonical,
    validate_goal_dims,
)
from learning.data.quality import describe, warnings
from learning.envs.compatibility import fit_demonstrations

RNG = np.random.default_rng(0)


# --- builders of real files ------------------------------------------------------------------


def write_npz(path: Path, **arrays: np.ndarray) -> Path:
    with open(path, "wb") as f:  # a file object keeps the name as given
        np.savez(f, **arrays)
    return path


def write_jsonl(path: Path, episodes: list[dict], *, raw_lines: list[str] = ()) -> Path:
    lines = [json.dumps(e) for e in episodes] + list(raw_lines)
    path.write_text("\n".join(lines) + "\n")
    return path


def episodes(lengths=(5, 7, 3), obs_dim=4, discrete=True, rewards=True) -> list[dict]:
    out = []
    for length in lengths:
        ep = {"observations": RNG.normal(size=(length, obs_dim)).round(3).tolist()}
        if discrete is not None:
            acts = RNG.integers(0, 3, length) if discrete else RNG.normal(size=(length, 2))
            ep["actions"] = acts.tolist()
        if rewards:
            ep["rewards"] = RNG.normal(size=length).round(3).tolist()
        out.append(ep)
    return out


def write_minari(path: Path, lengths=(4, 6), *, discrete=False, dict_obs=False, names=None):
    """Minari layout; returns per episode what was written, observations as parsing flattens them."""
    written = []
    with h5py.File(path, "w") as f:
        for n, length in zip(names or range(len(lengths)), lengths, strict=True):
            g = f.create_group(f"episode_{n}")
            obs = RNG.normal(size=(length + 1, 5))
            if dict_obs:  # keys created out of order: parsing sorts them (a, b)
                g["observations/b"] = obs[:, 3:]
                g["observations/a"] = obs[:, :3]
            else:
                g["observations"] = obs
            ep = {
                "obs": obs,
                "actions": RNG.integers(0, 4, length) if discrete else RNG.normal(size=(length, 2)),
                "rewards": RNG.normal(size=length),
                "terminations": np.arange(length) == length - 1,
                "truncations": np.zeros(length, bool),
            }
            for key in ("actions", "rewards", "terminations", "truncations"):
                g[key] = ep[key]
            written.append(ep)
    return written


def write_robomimic(path: Path, lengths=(5, 3), names=None, next_obs=True):
    written = []
    with h5py.File(path, "w") as f:
        for n, length in zip(names or range(len(lengths)), lengths, strict=True):
            g = f.create_group(f"data/demo_{n}")
            ep = {
                "eef_pos": RNG.normal(size=(length, 3)),
                "agentview": RNG.integers(0, 255, (length, 2, 2, 3)).astype(np.uint8),
                "actions": RNG.normal(size=(length, 7)),
                "rewards": RNG.normal(size=length),
                "dones": np.arange(length) == length - 1,
            }
            for key in ("eef_pos", "agentview"):
                g.create_dataset(f"obs/{key}", data=ep[key])
                if next_obs:
                    g.create_dataset(f"next_obs/{key}", data=ep[key] + 1)
            for key in ("actions", "rewards", "dones"):
                g.create_dataset(key, data=ep[key])
            written.append(ep)
    return written


def robomimic_obs(ep: dict) -> np.ndarray:
    """Sorted keys (agentview, eef_pos), trailing dims flattened."""
    return np.hstack([ep["agentview"].reshape(len(ep["actions"]), -1), ep["eef_pos"]])


def rejects(path: Path, field: str, *words: str) -> DataError:
    with pytest.raises(DataError) as caught:
        load_demonstrations(path)
    assert caught.value.field == field, caught.value
    for word in words:
        assert word in caught.value.detail, caught.value
    return caught.value


def demos_equal(a: Demonstrations, b: Demonstrations) -> None:
    for name in ("observations", "actions", "episode_ids", "rewards", "terminals",
                 "truncations", "next_observations"):  # fmt: skip
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and np.array_equal(x, y), name
    assert a.action_spec == b.action_spec


# --- npz -------------------------------------------------------------------------------------


class TestNpz:
    def test_discrete_round_trip(self, tmp_path):
        obs = RNG.normal(size=(10, 4))
        arrays = dict(
            observations=obs, actions=RNG.integers(0, 3, 10), rewards=RNG.normal(size=10),
            terminals=np.arange(10) % 5 == 4, truncations=np.zeros(10, bool),
            next_observations=obs + 1, episode_ids=np.repeat([7, 3], 5),
        )  # fmt: skip
        demos, fmt = load_demonstrations(write_npz(tmp_path / "d.npz", **arrays))
        assert fmt == "npz"
        assert demos.observations.dtype == np.float32
        np.testing.assert_array_equal(demos.observations, obs.astype(np.float32))
        assert demos.actions.dtype == np.int64
        np.testing.assert_array_equal(demos.actions, arrays["actions"])
        np.testing.assert_array_equal(demos.episode_ids, np.repeat([0, 1], 5))
        np.testing.assert_array_equal(demos.rewards, arrays["rewards"].astype(np.float32))
        np.testing.assert_array_equal(demos.terminals, arrays["terminals"])
        np.testing.assert_array_equal(demos.next_observations, (obs + 1).astype(np.float32))
        assert demos.action_spec == ActionSpec("discrete", 1, int(arrays["actions"].max()) + 1)

    @pytest.mark.parametrize("shape", [(12,), (12, 3)])
    def test_continuous_actions_and_bounds(self, tmp_path, shape):
        actions = RNG.normal(size=shape)
        demos, _ = load_demonstrations(
            write_npz(tmp_path / "d.npz", observations=RNG.normal(size=(12, 2)), actions=actions)
        )
        expected = actions.reshape(12, -1).astype(np.float32)
        np.testing.assert_array_equal(demos.actions, expected)
        spec = demos.action_spec
        assert (spec.type, spec.dim) == ("continuous", expected.shape[1])
        assert spec.low == expected.min(axis=0).tolist()
        assert spec.high == expected.max(axis=0).tolist()

    def test_bool_actions_are_discrete(self, tmp_path):
        path = write_npz(tmp_path / "d.npz", observations=np.ones((3, 1)), actions=np.array([1, 0, 1], bool))
        demos, _ = load_demonstrations(path)
        assert demos.actions.dtype == np.int64 and demos.action_spec.num_actions == 2

    def test_observation_only(self, tmp_path):
        demos, _ = load_demonstrations(write_npz(tmp_path / "d.npz", observations=np.eye(3)))
        assert demos.actions is None and demos.action_spec == ActionSpec("none")
        assert demos.num_episodes == 1

    def test_episodes_from_starts(self, tmp_path):
        starts = np.array([1, 0, 0, 1, 0, 1], bool)
        demos, _ = load_demonstrations(
            write_npz(tmp_path / "d.npz", observations=np.ones((6, 2)), episode_starts=starts)
        )
        np.testing.assert_array_equal(demos.episode_ids, [0, 0, 0, 1, 1, 2])

    def test_episodes_from_terminals_or_truncations(self, tmp_path):
        path = write_npz(
            tmp_path / "d.npz", observations=np.ones((7, 2)),
            terminals=np.array([0, 1, 0, 0, 0, 0, 0]), timeouts=np.array([0, 0, 0, 1, 0, 0, 0]),
        )  # fmt: skip
        demos, _ = load_demonstrations(path)
        np.testing.assert_array_equal(demos.episode_ids, [0, 0, 1, 1, 2, 2, 2])
        np.testing.assert_array_equal(demos.truncations, [0, 0, 0, 1, 0, 0, 0])  # D4RL name

    def test_compressed_big_endian_fortran_and_extra_arrays(self, tmp_path):
        obs = np.asfortranarray(RNG.normal(size=(20, 3)).astype(">f8"))
        with open(tmp_path / "d.npz", "wb") as f:
            np.savez_compressed(f, observations=obs, actions=np.arange(20) % 2, infos=np.ones(4))
        demos, _ = load_demonstrations(tmp_path / "d.npz")
        np.testing.assert_array_equal(demos.observations, obs.astype(np.float32))
        assert demos.observations.flags.c_contiguous

    def test_pickled_object_array_is_rejected_unopened(self, tmp_path):
        with open(tmp_path / "d.npz", "wb") as f:
            np.savez(f, observations=np.ones((1, 2)), actions=np.array([Trap()]), allow_pickle=True)
        rejects(tmp_path / "d.npz", "actions", "pickled")  # a Trap unpickled would fail the test

    def test_non_contiguous_episode_ids(self, tmp_path):
        path = write_npz(tmp_path / "d.npz", observations=np.ones((4, 1)), episode_ids=np.array([0, 1, 0, 2]))
        rejects(path, "episode_ids", "episode 0", "rows 0 and 2")

    def test_missing_observations_lists_found_arrays(self, tmp_path):
        rejects(write_npz(tmp_path / "d.npz", obs=np.ones((2, 2))), "observations", "obs")

    def test_one_dimensional_observations(self, tmp_path):
        rejects(write_npz(tmp_path / "d.npz", observations=np.ones(5)), "observations", "2-D", "(T, 1)")


class Trap:
    """Unpickling a Trap raises AssertionError instead of giving back an object."""

    def __reduce__(self):
        return (_record_unpickling, ())


def _record_unpickling():
    raise AssertionError("an object array was unpickled")


# --- rejections that apply to every format ------------------------------------------------------


class TestRejects:
    def test_unknown_format(self, tmp_path):
        (tmp_path / "d.bin").write_bytes(b"\x00\x01garbage")
        rejects(tmp_path / "d.bin", "file", "unrecognised")

    def test_hints_for_npy_and_pickle(self, tmp_path):
        np.save(tmp_path / "a.npy", np.ones(3))
        rejects(tmp_path / "a.npy", "file", "numpy.savez")
        (tmp_path / "p.pkl").write_bytes(b"\x80\x04\x95")
        rejects(tmp_path / "p.pkl", "file", "pickle")

    def test_empty_file(self, tmp_path):
        (tmp_path / "e").write_bytes(b"")
        rejects(tmp_path / "e", "file", "empty")

    def test_truncated_zip(self, tmp_path):
        data = write_npz(tmp_path / "d.npz", observations=np.ones((100, 4))).read_bytes()
        (tmp_path / "t.npz").write_bytes(data[: len(data) // 2])
        rejects(tmp_path / "t.npz", "file", "truncated")

    def test_corrupt_zip_member(self, tmp_path):
        data = bytearray(write_npz(tmp_path / "d.npz", observations=np.zeros((100, 4))).read_bytes())
        data[400] ^= 0xFF  # inside the observations payload: the CRC no longer matches
        (tmp_path / "c.npz").write_bytes(bytes(data))
        rejects(tmp_path / "c.npz", "observations", "corrupt")

    def test_truncated_hdf5(self, tmp_path):
        write_minari(tmp_path / "m.h5")
        data = (tmp_path / "m.h5").read_bytes()
        (tmp_path / "t.h5").write_bytes(data[: len(data) // 2])
        rejects(tmp_path / "t.h5", "file", "HDF5")

    def test_actions_and_observations_lengths_differ(self, tmp_path):
        path = write_npz(tmp_path / "d.npz", observations=np.ones((5, 2)), actions=np.zeros(4, int))
        rejects(path, "actions", "4 rows", "observations has 5")

    @pytest.mark.parametrize("array", ["observations", "actions", "rewards", "next_observations"])
    def test_nan_or_inf_names_array_and_row(self, tmp_path, array):
        arrays = dict(
            observations=np.ones((6, 2)), actions=np.ones((6, 2)), rewards=np.ones(6),
            next_observations=np.ones((6, 2)),
        )  # fmt: skip
        arrays[array][3] = np.inf if array == "rewards" else np.nan
        rejects(write_npz(tmp_path / "d.npz", **arrays), array, "row 3", "NaN or Inf")

    def test_float64_overflowing_float32(self, tmp_path):
        obs = np.ones((3, 2))
        obs[1, 1] = 1e300
        rejects(write_npz(tmp_path / "d.npz", observations=obs), "observations", "row 1")

    def test_empty_dataset(self, tmp_path):
        rejects(write_npz(tmp_path / "d.npz", observations=np.ones((0, 3))), "observations", "empty")

    @pytest.mark.parametrize(
        ("array", "value", "word"),
        [("observations", np.array([["a", "b"]]), "strings"),
         ("actions", np.array([1 + 2j]), "complex")],
    )  # fmt: skip
    def test_non_numeric(self, tmp_path, array, value, word):
        arrays = {"observations": np.ones((1, 2)), "actions": np.zeros(1, int), array: value}
        rejects(write_npz(tmp_path / "d.npz", **arrays), array, word)

    def test_negative_discrete_action(self, tmp_path):
        path = write_npz(tmp_path / "d.npz", observations=np.ones((3, 2)), actions=np.array([0, -1, 1]))
        rejects(path, "actions", "row 1", "start at 0")

    def test_huge_discrete_action_id(self, tmp_path):
        path = write_npz(tmp_path / "d.npz", observations=np.ones((2, 2)), actions=np.array([0, 10**9]))
        rejects(path, "actions", str(10**9))

    def test_flags_must_be_zero_or_one(self, tmp_path):
        path = write_npz(tmp_path / "d.npz", observations=np.ones((3, 2)), terminals=np.array([0, 2, 1]))
        rejects(path, "terminals", "row 1")

    def test_observation_dim_limit(self, tmp_path, monkeypatch):
        monkeypatch.setattr(formats, "MAX_OBSERVATION_DIM", 8)
        rejects(write_npz(tmp_path / "d.npz", observations=np.ones((2, 9))), "observations", "9 features")

    def test_declared_size_limit_checked_before_reading(self, tmp_path, monkeypatch):
        monkeypatch.setattr(formats, "MAX_ARRAY_BYTES", 1000)
        rejects(write_npz(tmp_path / "d.npz", observations=np.ones((100, 4))), "observations", "limit")

    def test_unreadable_path(self, tmp_path):
        rejects(tmp_path / "missing.npz", "file", "cannot be read")


class TestDamagedFiles:
    """Random byte damage to a valid file gives DataError (or a dataset), never another error."""

    @pytest.mark.parametrize("fmt", ["npz", "minari", "robomimic", "jsonl"])
    def test_every_damage_is_a_data_error(self, tmp_path, fmt):
        source = tmp_path / "source"
        if fmt == "npz":
            write_npz(source, observations=np.ones((20, 3)), actions=np.arange(20) % 2, rewards=np.ones(20))
        elif fmt == "minari":
            write_minari(source, (3, 4), dict_obs=True)
        elif fmt == "robomimic":
            write_robomimic(source)
        else:
            write_jsonl(source, episodes())
        data, rng = source.read_bytes(), np.random.default_rng(0)
        damaged = tmp_path / "damaged"
        for _ in range(40):
            copy = bytearray(data[: rng.integers(1, len(data))] if rng.random() < 0.3 else data)
            for at in rng.integers(0, len(copy), 5):
                copy[at] = rng.integers(256)
            damaged.write_bytes(bytes(copy))
            try:
                load_demonstrations(damaged)
            except DataError:
                pass


# --- detection ---------------------------------------------------------------------------------


class TestDetect:
    def test_by_content_not_name(self, tmp_path):
        write_npz(tmp_path / "really_npz.jsonl", observations=np.ones((2, 2)))
        write_jsonl(tmp_path / "really_jsonl.npz", episodes())
        write_minari(tmp_path / "minari.txt")
        write_robomimic(tmp_path / "robomimic.npz")
        assert detect_format(tmp_path / "really_npz.jsonl") == "npz"
        assert detect_format(tmp_path / "really_jsonl.npz") == "jsonl"
        assert detect_format(tmp_path / "minari.txt") == "minari"
        assert detect_format(tmp_path / "robomimic.npz") == "robomimic"

    def test_hdf5_in_another_layout(self, tmp_path):
        with h5py.File(tmp_path / "x.h5", "w") as f:
            f["stuff"] = np.ones(3)
        rejects(tmp_path / "x.h5", "file", "neither", "stuff")


# --- Minari ------------------------------------------------------------------------------------


class TestMinari:
    @pytest.mark.parametrize("discrete", [False, True])
    def test_round_trip(self, tmp_path, discrete):
        written = write_minari(tmp_path / "m.h5", (4, 6, 2), discrete=discrete, names=[2, 10, 3])
        demos, fmt = load_demonstrations(tmp_path / "m.h5")
        assert fmt == "minari"
        order = [0, 2, 1]  # episode_2, episode_3, episode_10
        obs = np.concatenate([written[i]["obs"][:-1] for i in order])
        np.testing.assert_array_equal(demos.observations, obs.astype(np.float32))
        nxt = np.concatenate([written[i]["obs"][1:] for i in order])
        np.testing.assert_array_equal(demos.next_observations, nxt.astype(np.float32))
        actions = np.concatenate([written[i]["actions"] for i in order])
        np.testing.assert_array_equal(demos.actions, actions.astype(demos.actions.dtype))
        assert demos.action_spec.type == ("discrete" if discrete else "continuous")
        np.testing.assert_array_equal(demos.episode_ids, np.repeat([0, 1, 2], [4, 2, 6]))
        np.testing.assert_array_equal(
            demos.terminals, np.concatenate([written[i]["terminations"] for i in order])
        )
        np.testing.assert_array_equal(
            demos.rewards, np.concatenate([written[i]["rewards"] for i in order]).astype(np.float32)
        )

    def test_dict_observations_flattened_in_sorted_key_order(self, tmp_path):
        written = write_minari(tmp_path / "m.h5", (3,), dict_obs=True)
        demos, _ = load_demonstrations(tmp_path / "m.h5")
        np.testing.assert_array_equal(demos.observations, written[0]["obs"][:-1].astype(np.float32))
        np.testing.assert_array_equal(demos.next_observations, written[0]["obs"][1:].astype(np.float32))

    def test_observations_need_one_more_row_than_actions(self, tmp_path):
        with h5py.File(tmp_path / "m.h5", "w") as f:
            f["episode_0/observations"] = np.ones((5, 2))
            f["episode_0/actions"] = np.ones((5, 1))
        rejects(tmp_path / "m.h5", "episode_0/actions", "5 rows", "episode_0/observations", "T+1")

    def test_ragged_episodes(self, tmp_path):
        with h5py.File(tmp_path / "m.h5", "w") as f:
            f["episode_0/observations"] = np.ones((3, 2))
            f["episode_1/observations"] = np.ones((3, 5))
        rejects(tmp_path / "m.h5", "episode_1/observations", "ragged")

    def test_nan_names_episode_and_row(self, tmp_path):
        obs = np.ones((4, 2))
        obs[2, 0] = np.nan
        with h5py.File(tmp_path / "m.h5", "w") as f:
            f["episode_0/observations"] = np.ones((3, 2))
            f["episode_1/observations"] = obs
        rejects(tmp_path / "m.h5", "episode_1/observations", "row 2")

    def test_nan_in_final_observation_names_its_row(self, tmp_path):
        obs = np.ones((4, 2))
        obs[3, 1] = np.inf  # only in next_observations
        with h5py.File(tmp_path / "m.h5", "w") as f:
            f["episode_0/observations"] = obs
        rejects(tmp_path / "m.h5", "episode_0/observations", "row 3")

    def test_episode_must_be_a_group(self, tmp_path):
        with h5py.File(tmp_path / "m.h5", "w") as f:
            f["episode_0"] = np.ones((3, 2))
        rejects(tmp_path / "m.h5", "episode_0", "group")

    def test_empty_episode(self, tmp_path):
        with h5py.File(tmp_path / "m.h5", "w") as f:
            f["episode_0/observations"] = np.ones((1, 2))
        rejects(tmp_path / "m.h5", "episode_0", "empty")

    def test_string_dataset(self, tmp_path):
        with h5py.File(tmp_path / "m.h5", "w") as f:
            f["episode_0/observations"] = np.array([b"ab", b"cd", b"ef"])
        rejects(tmp_path / "m.h5", "episode_0/observations", "strings")

    def test_data_outside_the_file_is_never_read(self, tmp_path):
        secret = tmp_path / "secret.bin"
        secret.write_bytes(np.ones(6).tobytes())
        with h5py.File(tmp_path / "m.h5", "w") as f:
            f.create_dataset("episode_0/observations", (3, 2), "f8", external=[(str(secret), 0, 48)])
        rejects(tmp_path / "m.h5", "episode_0/observations", "outside the file")
        with h5py.File(tmp_path / "l.h5", "w") as f:
            f["episode_0"] = h5py.ExternalLink(str(tmp_path / "m.h5"), "/episode_0")
        rejects(tmp_path / "l.h5", "episode_0", "link")


# --- robomimic ---------------------------------------------------------------------------------


class TestRobomimic:
    def test_round_trip(self, tmp_path):
        written = write_robomimic(tmp_path / "r.hdf5", (5, 3, 4), names=[1, 11, 2])
        demos, fmt = load_demonstrations(tmp_path / "r.hdf5")
        assert fmt == "robomimic"
        order = [0, 2, 1]  # demo_1, demo_2, demo_11
        obs = np.concatenate([robomimic_obs(written[i]) for i in order])
        np.testing.assert_array_equal(demos.observations, obs.astype(np.float32))
        np.testing.assert_array_equal(demos.next_observations, (obs + 1).astype(np.float32))
        actions = np.concatenate([written[i]["actions"] for i in order])
        np.testing.assert_array_equal(demos.actions, actions.astype(np.float32))
        np.testing.assert_array_equal(demos.terminals, np.concatenate([written[i]["dones"] for i in order]))
        assert demos.observation_dim == 12 + 3
        np.testing.assert_array_equal(demos.episode_lengths(), [5, 4, 3])

    def test_without_next_obs(self, tmp_path):
        write_robomimic(tmp_path / "r.hdf5", next_obs=False)
        assert load_demonstrations(tmp_path / "r.hdf5")[0].next_observations is None

    def test_obs_and_actions_lengths_differ(self, tmp_path):
        with h5py.File(tmp_path / "r.hdf5", "w") as f:
            f["data/demo_0/obs/pos"] = np.ones((4, 2))
            f["data/demo_0/actions"] = np.ones((5, 2))
        rejects(tmp_path / "r.hdf5", "data/demo_0/obs/pos", "4 rows", "data/demo_0/actions has 5")

    def test_ragged_obs_key(self, tmp_path):
        with h5py.File(tmp_path / "r.hdf5", "w") as f:
            for n, width in ((0, 2), (1, 3)):
                f[f"data/demo_{n}/obs/pos"] = np.ones((4, width))
                f[f"data/demo_{n}/actions"] = np.ones((4, 2))
        rejects(tmp_path / "r.hdf5", "data/demo_1/obs/pos", "ragged")


# --- JSON Lines and JSON bodies ------------------------------------------------------------------


class TestJson:
    @pytest.mark.parametrize("discrete", [True, False, None])
    def test_jsonl_round_trip(self, tmp_path, discrete):
        eps = episodes(discrete=discrete)
        path = write_jsonl(tmp_path / "d.jsonl", eps[:2], raw_lines=["", "   ", json.dumps(eps[2])])
        demos, fmt = load_demonstrations(path)
        assert fmt == "jsonl"
        obs = np.concatenate([np.array(e["observations"]) for e in eps])
        np.testing.assert_array_equal(demos.observations, obs.astype(np.float32))
        np.testing.assert_array_equal(demos.episode_lengths(), [5, 7, 3])
        if discrete is None:
            assert demos.action_spec.type == "none"
        else:
            actions = np.concatenate([np.array(e["actions"]) for e in eps])
            assert demos.action_spec.type == ("discrete" if discrete else "continuous")
            np.testing.assert_array_equal(demos.actions, actions.astype(demos.actions.dtype))
        rewards = np.concatenate([e["rewards"] for e in eps]).astype(np.float32)
        np.testing.assert_array_equal(demos.rewards, rewards)

    def test_one_float_makes_actions_continuous(self):
        eps = [{"observations": [[0], [1]], "actions": [0, 1]}, {"observations": [[2]], "actions": [0.5]}]
        demos = demonstrations_from_episodes(eps)
        assert demos.action_spec.type == "continuous" and demos.actions.shape == (3, 1)

    def test_bool_actions_are_discrete(self):
        demos = demonstrations_from_episodes([{"observations": [[0], [1]], "actions": [True, False]}])
        assert demos.action_spec == ActionSpec("discrete", 1, 2)

    def test_utf8_bom(self, tmp_path):
        (tmp_path / "d.jsonl").write_bytes(b"\xef\xbb\xbf" + json.dumps(episodes()[0]).encode())
        assert load_demonstrations(tmp_path / "d.jsonl")[0].num_transitions == 5

    def test_bad_line_is_named(self, tmp_path):
        path = write_jsonl(tmp_path / "d.jsonl", episodes(), raw_lines=["", '{"observations": [[1, 2'])
        rejects(path, "line 5", "not valid JSON")

    def test_nan_literal(self, tmp_path):
        path = write_jsonl(tmp_path / "d.jsonl", [], raw_lines=['{"observations": [[1], [NaN]]}'])
        rejects(path, "line 1", "observations", "row 1")

    @pytest.mark.parametrize(
        ("episode", "words"),
        [({"observations": [[1, 2], [3]]}, ["ragged"]),
         ({"observations": [[1, "a"]]}, ["strings"]),
         ({"observations": [[1, None]]}, ["null"]),
         ({"observations": []}, ["empty"]),
         ({"observations": [[1], [2]], "actions": [0]}, ["actions", "1 rows", "observations has 2"]),
         ({"observations": [[1]], "actions": [-1]}, ["start at 0"]),
         ({"observations": [[1]], "action": [0]}, ["unknown field 'action'"]),
         ([[1, 2]], ["JSON object"])],
    )  # fmt: skip
    def test_bad_episode(self, tmp_path, episode, words):
        path = write_jsonl(tmp_path / "d.jsonl", [episodes()[0], episode])
        rejects(path, "line 2", *words)

    def test_ragged_widths_across_episodes(self, tmp_path):
        path = write_jsonl(tmp_path / "d.jsonl", episodes(obs_dim=4) + episodes(obs_dim=5))
        rejects(path, "line 4", "observations", "(5,)", "(4,)")

    def test_fields_must_be_consistent(self, tmp_path):
        path = write_jsonl(tmp_path / "d.jsonl", episodes(discrete=True) + episodes(discrete=None))
        rejects(path, "line 4", "lacks actions", "line 1")

    def test_only_blank_lines(self, tmp_path):
        (tmp_path / "d.jsonl").write_text("\n  \n{\n")
        rejects(tmp_path / "d.jsonl", "line 3", "not valid JSON")
        with pytest.raises(DataError) as caught:
            demonstrations_from_episodes([])
        assert caught.value.field == "episodes"

    def test_body_errors_name_the_episode(self):
        with pytest.raises(DataError) as caught:
            demonstrations_from_episodes([episodes()[0], {"observations": [[1, 2, 3, float("inf")]]}])
        assert caught.value.field == "episodes[1]"


# --- canonical form ----------------------------------------------------------------------------


class TestCanonical:
    @pytest.mark.parametrize("kind", ["discrete", "continuous", "none"])
    def test_exact_round_trip(self, tmp_path, kind):
        obs = RNG.normal(size=(9, 3)).astype(np.float32)
        actions = {
            "discrete": RNG.integers(0, 3, 9),
            "continuous": RNG.normal(size=(9, 2)).astype(np.float32),
            "none": None,
        }[kind]
        spec = {
            "discrete": ActionSpec("discrete", 1, 6),  # the env's n, more than the data shows
            "continuous": ActionSpec("continuous", 2, None, [-2.0, -0.4], [2.0, 0.4]),
            "none": ActionSpec("none"),
        }[kind]
        demos = Demonstrations(
            observations=obs, actions=actions, episode_ids=np.repeat(np.arange(3), 3),
            rewards=RNG.normal(size=9).astype(np.float32), terminals=np.arange(9) % 3 == 2,
            truncations=np.zeros(9, bool), next_observations=obs[::-1].copy(), action_spec=spec,
        )  # fmt: skip
        save_canonical(demos, tmp_path / "canonical")
        assert (tmp_path / "canonical").exists()
        loaded, fmt = load_demonstrations(tmp_path / "canonical")
        assert fmt == "npz"
        demos_equal(loaded, demos)

    def test_round_trip_of_parsed_jsonl(self, tmp_path):
        demos, _ = load_demonstrations(write_jsonl(tmp_path / "d.jsonl", episodes()))
        save_canonical(demos, tmp_path / "c.npz")
        demos_equal(load_demonstrations(tmp_path / "c.npz")[0], demos)


# --- environment and goal checks -------------------------------------------------------------------


def npz_demos(tmp_path, obs_dim, actions) -> Demonstrations:
    path = write_npz(
        tmp_path / "d.npz", observations=RNG.normal(size=(len(actions), obs_dim)), actions=actions
    )
    return load_demonstrations(path)[0]


class TestValidateAgainstEnv:
    def test_cartpole(self, tmp_path):
        demos = npz_demos(tmp_path, 4, np.array([0, 0, 0]))
        assert fit_demonstrations(demos, "CartPole-v1") == ActionSpec("discrete", 1, 2)

    def test_checks_the_data_not_a_wider_stored_spec(self):
        demos = Demonstrations(
            observations=np.zeros((2, 4), np.float32), actions=np.array([0, 1]),
            episode_ids=np.zeros(2, np.int64), action_spec=ActionSpec("discrete", 1, 6),
        )  # fmt: skip
        assert fit_demonstrations(demos, "CartPole-v1").num_actions == 2

    def test_pendulum_bounds(self, tmp_path):
        demos = npz_demos(tmp_path, 3, RNG.uniform(-1, 1, size=5))
        assert fit_demonstrations(demos, "Pendulum-v1") == ActionSpec("continuous", 1, None, [-2.0], [2.0])

    def test_observation_only_takes_the_env_spec(self, tmp_path):
        demos = load_demonstrations(write_npz(tmp_path / "d.npz", observations=np.ones((2, 3))))[0]
        assert fit_demonstrations(demos, "Pendulum-v1").type == "continuous"

    @pytest.mark.parametrize(
        ("env_id", "obs_dim", "actions", "field", "word"),
        [("CartPole-v1", 5, np.array([0, 1]), "observations", "have 4"),
         ("CartPole-v1", 4, np.array([0, 2]), "actions", "id 2"),
         ("CartPole-v1", 4, np.array([0.5, 1.0]), "actions", "continuous"),
         ("Pendulum-v1", 3, np.array([0, 1]), "actions", "discrete"),
         ("Pendulum-v1", 3, np.ones((2, 2)), "actions", "2 dims"),
         ("NoSuchEnv-v0", 3, np.array([0]), "env_id", "unsupported environment"),
         ("os:Foo-v0", 3, np.array([0]), "env_id", "unsupported environment"),
         ("FrozenLake-v1", 1, np.array([0]), "env_id", "supported: CartPole-v1")],
    )  # fmt: skip
    def test_mismatches(self, tmp_path, env_id, obs_dim, actions, field, word):
        demos = npz_demos(tmp_path, obs_dim, actions)
        with pytest.raises(DataError) as caught:
            fit_demonstrations(demos, env_id)
        assert caught.value.field == field and word in caught.value.detail, caught.value


class TestGoalDims:
    @pytest.mark.parametrize(
        ("given", "expected"),
        [("0, 2", [0, 2]), ("3,1", [3, 1]), ([1, np.int64(2)], [1, 2]), ("", []), (None, [])],
    )  # fmt: skip
    def test_parses(self, given, expected):
        assert validate_goal_dims(given, 4) == expected

    @pytest.mark.parametrize(
        ("given", "word"),
        [("0,4", "out of range"), ([-1], "out of range"), ("1,1", "more than once"),
         ("1.5", "not an integer"), ("a", "not an integer"), ("1,,2", "not an integer"),
         ([1.0], "not an integer"), ([True], "not an integer"), ("0,1,2,3", "every")],
    )  # fmt: skip
    def test_rejects(self, given, word):
        with pytest.raises(DataError) as caught:
            validate_goal_dims(given, 4)
        assert caught.value.field == "goal_dims" and word in caught.value.detail


# --- statistics and warnings -------------------------------------------------------------------


def make_demos(lengths, obs_dim=4, rewards=True, actions=True, obs=None) -> Demonstrations:
    total = sum(lengths)
    obs = RNG.normal(size=(total, obs_dim)) if obs is None else obs
    return demonstrations_from_episodes(
        [
            {
                "observations": obs[a:b].tolist(),
                **({"actions": RNG.integers(0, 2, b - a).tolist()} if actions else {}),
                **({"rewards": RNG.normal(size=b - a).tolist()} if rewards else {}),
            }
            for a, b in zip(np.cumsum([0, *lengths[:-1]]), np.cumsum(lengths), strict=True)
        ]
    )


class TestDescribe:
    def test_numbers_match_numpy(self):
        demos = make_demos([3, 8, 5, 1])
        stats = describe(demos)
        returns = np.array([demos.rewards[s].astype(np.float64).sum() for s in demos.episode_slices()])
        lengths = np.array([3, 8, 5, 1])
        assert stats["num_episodes"] == 4 and stats["num_transitions"] == 17
        assert stats["observation_dim"] == 4
        assert stats["action"] == demos.action_spec.to_dict()
        for key, fn in (("mean", np.mean), ("std", np.std), ("min", np.min), ("max", np.max)):
            assert stats["episode_return"][key] == pytest.approx(fn(returns))
            assert stats["episode_length"][key] == pytest.approx(fn(lengths))
        json.dumps(stats)

    def test_without_rewards(self):
        assert describe(make_demos([2, 2], rewards=False))["episode_return"] is None


class TestWarnings:
    def test_clean_dataset_has_none(self):
        assert warnings(make_demos([5] * 12), "CartPole-v1") == []

    @pytest.mark.parametrize(
        ("env_id", "obs_dim", "episodes", "words"),
        [("CartPole-v1", 4, 5, ["only 5", "simple control", "10-50", "CartPole-v1"]),
         ("Hopper-v5", 11, 100, ["locomotion", "500-2000"]),
         ("Pusher-v5", 23, 50, ["manipulation", "100-500"]),
         (None, 3, 4, ["simple control", "guessed from observation_dim 3"]),
         (None, 17, 50, ["guessed from observation_dim 17", "locomotion"])],
    )  # fmt: skip
    def test_too_few_demonstrations(self, env_id, obs_dim, episodes, words):
        found = [w for w in warnings(make_demos([2] * episodes, obs_dim), env_id) if "rule of thumb" in w]
        assert len(found) == 1
        for word in words:
            assert word in found[0], found[0]

    def test_enough_for_locomotion(self):
        demos = make_demos([1] * 500, obs_dim=17)
        assert not [w for w in warnings(demos, "HalfCheetah-v5") if "rule of thumb" in w]

    def test_constant_features_are_named(self):
        obs = RNG.normal(size=(30, 5))
        obs[:, [1, 4]] = 7.0
        found = [w for w in warnings(make_demos([3] * 10, 5, obs=obs)) if "never change" in w]
        assert len(found) == 1 and "indices 1, 4" in found[0]

    def test_duplicates_count_and_share(self):
        obs = np.repeat(RNG.normal(size=(10, 3)), [5] + [1] * 9, axis=0)  # row 0 five times
        demos = Demonstrations(
            observations=obs.astype(np.float32), actions=np.zeros(14, np.int64),
            episode_ids=np.zeros(14, np.int64), rewards=np.ones(14, np.float32),
            action_spec=ActionSpec("discrete", 1, 1),
        )  # fmt: skip
        found = [w for w in warnings(demos) if "repeat" in w]
        assert len(found) == 1 and "4 of 14 transitions (28.6%)" in found[0]

    def test_different_actions_are_not_duplicates(self):
        demos = Demonstrations(
            observations=np.zeros((2, 3), np.float32), actions=np.array([0, 1]),
            episode_ids=np.zeros(2, np.int64), action_spec=ActionSpec("discrete", 1, 2),
        )  # fmt: skip
        assert not [w for w in warnings(demos) if "repeat" in w]

    def test_observation_only_and_no_rewards(self):
        found = warnings(make_demos([5] * 12, rewards=False, actions=False))
        assert any("observation-only" in w for w in found)
        assert any("no rewards" in w for w in found)

    def test_whole_number_continuous_actions(self):
        demos = demonstrations_from_episodes([{"observations": [[0], [1]], "actions": [1.0, 0.5]}])
        assert not any("whole-number" in w for w in warnings(demos))
        demos = demonstrations_from_episodes([{"observations": [[0], [1]], "actions": [[1.0], [0.0]]}])
        assert any("whole-number" in w for w in warnings(demos))

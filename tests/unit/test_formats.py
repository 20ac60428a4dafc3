"""The project's dataset format: round trip, validation, corruption and atomic writes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from skimo_cli.data import formats
from skimo_cli.data.formats import from_trajectories, load_dataset, save_dataset
from skimo_cli.errors import DataError


def _trajs(n=3, d=4, a=2, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        T = 5 + i
        done = np.zeros(T)
        done[-1] = 1
        out.append(
            {"obs": rng.normal(size=(T, d)), "actions": rng.uniform(-1, 1, (T, a)), "dones": done}
        )
    return out


def test_round_trip(tmp_path):
    ds = from_trajectories(_trajs(), {"env": "maze", "source": {"kind": "test"}})
    assert ds.num_trajectories == 3 and ds.num_steps == 5 + 6 + 7
    assert list(ds.lengths) == [5, 6, 7]
    save_dataset(ds, tmp_path / "maze")
    back = load_dataset(tmp_path / "maze")
    np.testing.assert_array_equal(back.observations, ds.observations)
    np.testing.assert_array_equal(back.offsets, ds.offsets)
    tr = back.trajectory(1)
    np.testing.assert_allclose(tr["obs"], _trajs()[1]["obs"].astype(np.float32))
    assert back.manifest["env"] == "maze" and back.manifest["num_trajectories"] == 3
    assert (
        back.manifest["obs_dim"] == 4 and back.manifest["format_version"] == formats.FORMAT_VERSION
    )
    assert len(back.manifest["data_sha256"]) == 64


def test_by_name_under_data_root(tmp_path, monkeypatch):
    monkeypatch.setenv("SKIMO_DATA_DIR", str(tmp_path / "root"))
    save_dataset(from_trajectories(_trajs()), tmp_path / "root" / "maze")
    assert load_dataset("maze").num_trajectories == 3
    with pytest.raises(DataError, match="no dataset 'kitchen'.*skimo data fetch kitchen"):
        load_dataset("kitchen")


@pytest.mark.parametrize(
    ("bad", "needle"),
    [
        (
            {"obs": np.zeros((3, 4)), "actions": np.zeros((2, 2)), "dones": np.zeros(3)},
            "lengths differ",
        ),
        ({"obs": np.zeros(3), "actions": np.zeros((3, 2)), "dones": np.zeros(3)}, "must be 2-D"),
        (
            {"obs": np.zeros((3, 5)), "actions": np.zeros((3, 2)), "dones": np.zeros(3)},
            "differ from the first",
        ),
    ],
)
def test_wrong_shapes(bad, needle):
    with pytest.raises(DataError, match=needle):
        from_trajectories([*_trajs(1), bad])


def test_corrupt_file_detected_by_checksum(tmp_path):
    save_dataset(from_trajectories(_trajs()), tmp_path / "d")
    arr = tmp_path / "d" / formats.ARRAYS_FILE
    raw = bytearray(arr.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    arr.write_bytes(bytes(raw))
    with pytest.raises(DataError, match="sha256 does not match"):
        load_dataset(tmp_path / "d")


def test_corrupt_dataset_names_the_command_that_re_creates_it(tmp_path, monkeypatch):
    monkeypatch.setenv("SKIMO_DATA_DIR", str(tmp_path / "root"))
    for root, where in ((tmp_path / "root", ""), (tmp_path / "my data", " --data-dir ")):
        save_dataset(from_trajectories(_trajs(), {"env": "kitchen"}), root / "kitchen")
        arr = root / "kitchen" / formats.ARRAYS_FILE
        raw = bytearray(arr.read_bytes())
        raw[len(raw) // 2] ^= 0xFF
        arr.write_bytes(bytes(raw))
        with pytest.raises(DataError) as err:
            load_dataset(root / "kitchen")
        hint = f"`skimo data fetch kitchen --force{where}"
        assert hint in err.value.message, err.value.message
        if where:
            assert f"--data-dir '{root}'`" in err.value.message
    save_dataset(from_trajectories(_trajs(), {"env": "maze"}), tmp_path / "custom")
    (tmp_path / "custom" / formats.ARRAYS_FILE).write_bytes(b"x")
    with pytest.raises(DataError, match="e.g. `skimo data fetch maze --force`"):
        load_dataset(tmp_path / "custom")


def test_truncated_archive(tmp_path):
    save_dataset(from_trajectories(_trajs()), tmp_path / "d")
    arr = tmp_path / "d" / formats.ARRAYS_FILE
    arr.write_bytes(arr.read_bytes()[:100])
    with pytest.raises(DataError, match="corrupt or truncated"):
        load_dataset(tmp_path / "d", verify=False)


def test_manifest_mismatch_and_missing(tmp_path):
    save_dataset(from_trajectories(_trajs()), tmp_path / "d")
    m = tmp_path / "d" / formats.MANIFEST_FILE
    data = json.loads(m.read_text())
    data["obs_dim"] = 30
    m.write_text(json.dumps(data))
    with pytest.raises(DataError, match="obs_dim is 4 but the manifest says 30"):
        load_dataset(tmp_path / "d")
    m.write_text("{not json")
    with pytest.raises(DataError, match="unreadable manifest"):
        load_dataset(tmp_path / "d")
    m.unlink()
    with pytest.raises(DataError, match="is not a skimo dataset"):
        load_dataset(tmp_path / "d")


def test_interrupted_save_leaves_old_dataset_intact(tmp_path, monkeypatch):
    target = tmp_path / "d"
    save_dataset(from_trajectories(_trajs(2)), target)
    before = (target / formats.ARRAYS_FILE).read_bytes()

    class Interrupted(BaseException):  # stands in for Ctrl-C / SIGTERM mid-write
        pass

    def boom(*a, **k):
        raise Interrupted

    monkeypatch.setattr(formats, "sha256_file", boom)
    with pytest.raises(Interrupted):
        save_dataset(from_trajectories(_trajs(3)), target)
    monkeypatch.undo()
    assert (target / formats.ARRAYS_FILE).read_bytes() == before
    assert load_dataset(target).num_trajectories == 2
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


def test_nan_rejected(tmp_path):
    t = _trajs(1)
    t[0]["obs"][0, 0] = np.nan
    with pytest.raises(DataError, match="NaN"):
        save_dataset(from_trajectories(t), tmp_path / "d")

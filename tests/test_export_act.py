"""`squeezelab export --format act`: files the original ACT loader reads unchanged.

The loader below reads exactly what tonyzhaozh/act `utils.py` reads, the way it reads
it: `episode_{id}.hdf5` for ids 0..N-1, the root attribute `sim`, `/observations/qpos`,
`/observations/qvel`, `/observations/images/<cam>` and `/action` (EpisodicDataset), all
episodes stacked with `torch.stack` (get_norm_stats), batches with the default collate."""

from __future__ import annotations

import json
import os

import h5py
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from squeezelab.cli import main  # noqa: E402
from squeezelab.episodes import read_episode  # noqa: E402
from squeezelab.export import ExportError  # noqa: E402
from squeezelab.export.act import IS_PAD, QVEL, export_act  # noqa: E402
from squeezelab.export.samples import write_dataset, write_trial  # noqa: E402

# ACT's loader subtracts numpy stats from torch tensors; numpy 2 warns about that (ACT's code, kept as is)
pytestmark = pytest.mark.filterwarnings("ignore:__array_wrap__:DeprecationWarning")


# --------------------------------------------------------------------------- ACT's loader, as it reads

class ActEpisodicDataset(torch.utils.data.Dataset):
    """What `utils.EpisodicDataset` does (sample_full_episode = False)."""

    def __init__(self, episode_ids, dataset_dir, camera_names, norm_stats, rng):
        self.episode_ids, self.dataset_dir = episode_ids, dataset_dir
        self.camera_names, self.norm_stats, self.rng = camera_names, norm_stats, rng
        self.is_sim = None
        self[0]

    def __len__(self):
        return len(self.episode_ids)

    def __getitem__(self, index):
        episode_id = self.episode_ids[index]
        dataset_path = os.path.join(self.dataset_dir, f"episode_{episode_id}.hdf5")
        with h5py.File(dataset_path, "r") as root:
            is_sim = root.attrs["sim"]
            original_action_shape = root["/action"].shape
            episode_len = original_action_shape[0]
            start_ts = self.rng.choice(episode_len)
            qpos = root["/observations/qpos"][start_ts]
            qvel = root["/observations/qvel"][start_ts]  # noqa: F841 - ACT reads it too
            image_dict = {cam: root[f"/observations/images/{cam}"][start_ts] for cam in self.camera_names}
            if is_sim:
                action = root["/action"][start_ts:]
                action_len = episode_len - start_ts
            else:
                action = root["/action"][max(0, start_ts - 1):]
                action_len = episode_len - max(0, start_ts - 1)
        self.is_sim = is_sim
        padded_action = np.zeros(original_action_shape, dtype=np.float32)
        padded_action[:action_len] = action
        is_pad = np.zeros(episode_len)
        is_pad[action_len:] = 1
        all_cam_images = np.stack([image_dict[c] for c in self.camera_names], axis=0)
        image_data = torch.from_numpy(all_cam_images)
        qpos_data = torch.from_numpy(qpos).float()
        action_data = torch.from_numpy(padded_action).float()
        is_pad = torch.from_numpy(is_pad).bool()
        image_data = torch.einsum("k h w c -> k c h w", image_data) / 255.0
        action_data = (action_data - self.norm_stats["action_mean"]) / self.norm_stats["action_std"]
        qpos_data = (qpos_data - self.norm_stats["qpos_mean"]) / self.norm_stats["qpos_std"]
        return image_data, qpos_data, action_data, is_pad


def act_get_norm_stats(dataset_dir, num_episodes):
    """What `utils.get_norm_stats` does."""
    all_qpos_data, all_action_data = [], []
    for episode_idx in range(num_episodes):
        dataset_path = os.path.join(dataset_dir, f"episode_{episode_idx}.hdf5")
        with h5py.File(dataset_path, "r") as root:
            qpos = root["/observations/qpos"][()]
            qvel = root["/observations/qvel"][()]  # noqa: F841
            action = root["/action"][()]
        all_qpos_data.append(torch.from_numpy(qpos))
        all_action_data.append(torch.from_numpy(action))
    all_qpos_data = torch.stack(all_qpos_data)
    all_action_data = torch.stack(all_action_data)
    action_mean = all_action_data.mean(dim=[0, 1], keepdim=True)
    action_std = torch.clip(all_action_data.std(dim=[0, 1], keepdim=True), 1e-2, np.inf)
    qpos_mean = all_qpos_data.mean(dim=[0, 1], keepdim=True)
    qpos_std = torch.clip(all_qpos_data.std(dim=[0, 1], keepdim=True), 1e-2, np.inf)
    return {"action_mean": action_mean.numpy().squeeze(), "action_std": action_std.numpy().squeeze(),
            "qpos_mean": qpos_mean.numpy().squeeze(), "qpos_std": qpos_std.numpy().squeeze(),
            "example_qpos": qpos}


def act_load_data(dataset_dir, num_episodes, camera_names, batch_size, seed=0):
    """What `utils.load_data` does (80/20 split by episode, default collate)."""
    rng = np.random.default_rng(seed)
    shuffled = rng.permutation(num_episodes)
    train_indices = shuffled[:int(0.8 * num_episodes)]
    val_indices = shuffled[int(0.8 * num_episodes):]
    norm_stats = act_get_norm_stats(dataset_dir, num_episodes)
    train = ActEpisodicDataset(train_indices, dataset_dir, camera_names, norm_stats, rng)
    val = ActEpisodicDataset(val_indices, dataset_dir, camera_names, norm_stats, rng)
    return (torch.utils.data.DataLoader(train, batch_size=batch_size, shuffle=True),
            torch.utils.data.DataLoader(val, batch_size=batch_size, shuffle=True), norm_stats, train.is_sim)


# --------------------------------------------------------------------------- tests

@pytest.fixture(scope="module")
def source(tmp_path_factory):
    d = tmp_path_factory.mktemp("src")
    write_dataset(d, 5, lengths=[40, 47, 53, 44, 50])
    write_trial(d, 5, steps=30, complete=False)
    return d


def test_squeezelab_files_as_they_are_do_not_load_in_act(source):
    """Why the export exists: the names, `qvel` and the lengths all stop ACT's loader."""
    with pytest.raises((FileNotFoundError, OSError)):
        act_get_norm_stats(str(source), 5)           # episode_0.hdf5 does not exist (episode_0000.hdf5 does)


@pytest.mark.parametrize("mode", ["pad", "cut"])
def test_act_loader_reads_the_export(source, tmp_path, mode):
    out = tmp_path / "act"
    r = export_act([source], out, length=mode)
    assert r.episodes == 5 and r.length == (53 if mode == "pad" else 40)
    assert sorted(p.name for p in out.glob("*.hdf5")) == [f"episode_{i}.hdf5" for i in range(5)]
    train, val, stats, is_sim = act_load_data(str(out), 5, ["wrist"], batch_size=2)
    assert is_sim
    assert stats["qpos_mean"].shape == (13,) and np.ndim(stats["action_mean"]) == 0
    for loader in (train, val):
        for image, qpos, action, is_pad in loader:
            assert image.shape[1:] == (1, 3, 24, 32) and image.dtype == torch.float32
            assert qpos.shape[1:] == (13,) and action.shape[1:] == (r.length, 1)
            assert is_pad.shape[1:] == (r.length,)
    meta = json.loads((out / "export.json").read_text())
    assert meta["episode_len"] == r.length and meta["camera_names"] == ["wrist"]
    assert meta["left_out"][0]["file"].endswith("episode_0005.hdf5")


def test_padding_repeats_the_last_observation_and_is_flagged(source, tmp_path):
    out = tmp_path / "act"
    r = export_act([source], out, length="pad")
    assert r.padded_steps == sum(53 - n for n in (40, 47, 53, 44, 50)) and r.dropped_steps == 0
    src = read_episode(source / "episode_0000.hdf5", images=True)
    with h5py.File(out / "episode_0.hdf5", "r") as f:
        assert f.attrs["valid_steps"] == 40 and f.attrs["recorded_steps"] == 40
        assert bool(f.attrs["sim"]) and f.attrs["length_mode"] == "pad"
        assert f.attrs["source_file"] == str((source / "episode_0000.hdf5").resolve())
        pad = f[IS_PAD][...]
        assert pad.dtype == bool and not pad[:40].any() and pad[40:].all()
        np.testing.assert_array_equal(f["observations/qpos"][:40], src.qpos)
        np.testing.assert_array_equal(f["observations/qpos"][40:], np.repeat(src.qpos[-1:], 13, axis=0))
        np.testing.assert_array_equal(f["action"][:40], src.action)
        assert (f["action"][40:] == 0).all()
        np.testing.assert_array_equal(f["observations/images/wrist"][39], src.images[-1])
        np.testing.assert_array_equal(f["observations/images/wrist"][52], src.images[-1])
        assert (f[QVEL][...] == 0).all() and f[QVEL].shape == (53, 13)
        t = f["time"][...]
        assert (np.diff(t) > 0).all()
        np.testing.assert_allclose(np.diff(t[39:]), 1 / 15)


def test_cut_drops_the_ends_and_invents_nothing(source, tmp_path):
    r = export_act([source], tmp_path / "act", length="cut")
    assert r.padded_steps == 0 and r.dropped_steps == sum(n - 40 for n in (40, 47, 53, 44, 50))
    src = read_episode(source / "episode_0002.hdf5")
    with h5py.File(tmp_path / "act" / "episode_2.hdf5", "r") as f:
        assert f["action"].shape == (40, 1) and not f[IS_PAD][...].any()
        np.testing.assert_array_equal(f["observations/qpos"][...], src.qpos[:40])


def test_cli_and_refusals(source, tmp_path, capsys):
    assert main(["export", str(source), "--format", "act", "--out", str(tmp_path / "a"),
                 "--include-incomplete"]) == 0
    assert len(list((tmp_path / "a").glob("episode_*.hdf5"))) == 6
    assert main(["export", str(source), "--format", "act", "--act-length", "stretch",
                 "--out", str(tmp_path / "b")]) == 2
    assert "--act-length" in capsys.readouterr().err
    with pytest.raises(ExportError, match="no trials"):
        export_act([], tmp_path / "c")

"""Training datasets on the real development data: MOT15/MOT17 folders, ignore rows, held-out frames, JDE label
lists, identity offsets across datasets."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from gsdt_core.training.augment import AugmentSettings, PairAugmenter, PairSource
from gsdt_core.training.datasets import (
    ConcatTrackingDataset,
    FrameRange,
    JDEDataset,
    MOTDataset,
    find_mot_sequences,
    jde_label_path,
    load_frame,
)


def _gt_rows(path: Path) -> np.ndarray:
    return np.loadtxt(path, delimiter=",", ndmin=2)


def test_mot15_every_row_is_a_person_and_frames_held_out(shared_data: Path) -> None:
    tud_dir = shared_data / "TUD-Stadtmitte"
    rows = _gt_rows(tud_dir / "gt" / "gt.txt")
    train = MOTDataset([tud_dir], keep=FrameRange(1, 140))
    val = MOTDataset([tud_dir], exclude=[FrameRange(1, 140)])
    (train_seq,), (val_seq,) = train.sequences, val.sequences
    assert [f.frame for f in train_seq.frames] == list(range(1, 141))
    assert [f.frame for f in val_seq.frames] == list(range(141, 180))
    assert sum(len(f.boxes) for f in train_seq.frames) == int((rows[:, 0] <= 140).sum())
    assert sum(len(f.boxes) for f in val_seq.frames) == int((rows[:, 0] > 140).sum())
    assert all(len(f.ignore) == 0 for f in train_seq.frames)
    first = rows[rows[:, 0] == 1]
    expected = np.stack([first[:, 2], first[:, 3], first[:, 2] + first[:, 4], first[:, 3] + first[:, 5]], 1)
    np.testing.assert_allclose(train_seq.frames[0].boxes, expected, rtol=1e-6)
    assert train.num_identities == len(np.unique(rows[rows[:, 0] <= 140, 1]))
    assert train_seq.frames[0].image_size == (640, 480)
    frame = load_frame(train_seq.frames[0])
    assert frame.image.shape == (480, 640, 3)
    np.testing.assert_allclose(frame.boxes, expected, rtol=1e-6)
    half = load_frame(train_seq.frames[0], reduction=2)
    assert half.image.shape == (240, 320, 3)
    np.testing.assert_allclose(half.boxes, expected / 2, rtol=1e-6)


def test_mot17_low_visibility_and_other_classes_become_ignore_regions(shared_data: Path) -> None:
    seq_dir = shared_data / "MOT17-mini" / "train" / "MOT17-04-FRCNN"
    rows = _gt_rows(seq_dir / "gt" / "gt.txt")
    rows = rows[rows[:, 0] == 1]
    conf, cls, vis = rows[:, 6], rows[:, 7], rows[:, 8]
    people = (cls == 1) & (conf == 1) & (vis >= 0.3)
    rec = MOTDataset([seq_dir], min_visibility=0.3).sequences[0].frames[0]
    assert len(rec.boxes) == int(people.sum())
    assert len(rec.ignore) == int((~people).sum())
    assert (~people & (cls == 1)).sum() > 0 and (cls != 1).sum() > 0  # both kinds of ignore rows exist here
    low_vis = rows[(cls == 1) & (vis < 0.3)][0]
    expected = [low_vis[2], low_vis[3], low_vis[2] + low_vis[4], low_vis[3] + low_vis[5]]
    assert any(np.allclose(box, expected) for box in rec.ignore)
    assert not any(np.allclose(box, expected) for box in rec.boxes)
    strict = MOTDataset([seq_dir], min_visibility=0.5).sequences[0].frames[0]
    assert len(strict.boxes) == int(((cls == 1) & (conf == 1) & (vis >= 0.5)).sum()) < len(rec.boxes)
    only_static = MOTDataset([seq_dir], ignore_classes=[7]).sequences[0].frames[0]
    hidden = ((cls == 1) & ~people) | (cls == 7)
    assert len(only_static.ignore) == int(hidden.sum())


def test_mot17_mini_counts_match_readme(shared_data: Path) -> None:
    ds = MOTDataset(find_mot_sequences(shared_data / "MOT17-mini"), min_visibility=0.5)
    assert len(ds.sequences) == 7
    assert sum(len(s) for s in ds.sequences) == 39
    assert sum(len(f.boxes) for s in ds.sequences for f in s.frames) == 534  # README: visibility >= 0.5


def test_identity_offsets_never_collide(shared_data: Path) -> None:
    tud = MOTDataset([shared_data / "TUD-Stadtmitte"], keep=FrameRange(1, 140), name="tud")
    mot = MOTDataset(find_mot_sequences(shared_data / "MOT17-mini"), name="mot17")
    both = ConcatTrackingDataset([tud, mot])
    assert both.id_offsets == [0, tud.num_identities]
    assert both.num_identities == tud.num_identities + mot.num_identities
    seen: dict[str, set[int]] = {"tud": set(), "mot17": set()}
    for entry in both.sequences:
        for rec in entry.sequence.frames[:2]:
            frame = load_frame(rec, entry.id_offset, reduction=8)
            seen[entry.source].update(int(i) for i in frame.ids)
    assert seen["tud"] and seen["mot17"]
    assert not seen["tud"] & seen["mot17"]
    assert max(seen["tud"]) < tud.num_identities <= min(seen["mot17"])
    assert max(seen["mot17"]) < both.num_identities
    # Per-sequence identities inside MOT17 are distinct too (MOT17-02 id 1 is not MOT17-04 id 1).
    firsts = [set(s.frames[0].ids.tolist()) for s in mot.sequences]
    assert sum(len(f) for f in firsts) == len(set().union(*firsts))


def _write_jde_example(root: Path, tud: Path) -> tuple[Path, list[np.ndarray]]:
    """Two real TUD frames as a JDE dataset: images/tud/img1/*.jpg, labels_with_ids/... with normalised rows."""
    rows = _gt_rows(tud / "gt" / "gt.txt")
    img_dir = root / "images" / "tud" / "img1"
    img_dir.mkdir(parents=True)
    lines, expected = [], []
    for k in (1, 2):
        shutil.copy(tud / "img1" / f"{k:06d}.jpg", img_dir / f"{k:06d}.jpg")
        r = rows[rows[:, 0] == k]
        label = jde_label_path(img_dir / f"{k:06d}.jpg")
        label.parent.mkdir(parents=True, exist_ok=True)
        text = [
            f"0 {int(i) + 100} {(x + w / 2) / 640:.6f} {(y + h / 2) / 480:.6f} {w / 640:.6f} {h / 480:.6f}"
            for i, x, y, w, h in r[:, 1:6]
        ]
        text.append("0 -1 0.9 0.5 0.05 0.2")  # a person of unknown identity
        text.append("1 3 0.1 0.1 0.05 0.05")  # another class: ignored region
        label.write_text("\n".join(text) + "\n")
        expected.append(np.stack([r[:, 2], r[:, 3], r[:, 2] + r[:, 4], r[:, 3] + r[:, 5]], 1))
        lines.append(f"images/tud/img1/{k:06d}.jpg")
    (root / "tud.train").write_text("\n".join(lines) + "\n")
    return root / "tud.train", expected


def test_jde_label_list_parsing(tmp_path: Path, shared_data: Path) -> None:
    list_file, expected = _write_jde_example(tmp_path, shared_data / "TUD-Stadtmitte")
    assert jde_label_path(Path("/d/images/a/img1/000001.jpg")) == Path("/d/labels_with_ids/a/img1/000001.txt")
    ds = JDEDataset(list_file)
    assert len(ds.sequences) == 1 and len(ds.sequences[0]) == 2
    for k, rec in enumerate(ds.sequences[0].frames):
        assert rec.normalised and rec.frame == k + 1
        frame = load_frame(rec)
        n = len(expected[k])
        np.testing.assert_allclose(frame.boxes[:n], expected[k], atol=0.01)
        np.testing.assert_allclose(frame.boxes[n], [0.875 * 640, 0.4 * 480, 0.925 * 640, 0.6 * 480], atol=0.01)
        assert frame.ids[n] == -1 and (frame.ids[:n] >= 0).all()
        np.testing.assert_allclose(frame.ignore, [[0.075 * 640, 0.075 * 480, 0.125 * 640, 0.125 * 480]], atol=0.01)
    assert ds.num_identities == len(set(ds.sequences[0].frames[0].ids[:-1]) | set(ds.sequences[0].frames[1].ids[:-1]))
    # The same identity keeps its index from frame to frame.
    f1, f2 = ds.sequences[0].frames
    assert set(f1.ids[:-1].tolist()) & set(f2.ids[:-1].tolist())
    # Through the augmenter (letterbox 640x480 -> 256x256: scale 0.4, 32 px of padding above).
    pair = PairAugmenter(AugmentSettings(output_size=(256, 256), train=False))(
        [PairSource(f1, f2)], np.random.default_rng(0)
    )
    np.testing.assert_allclose(pair.boxes[: len(expected[1])], expected[1] * 0.4 + [0, 32, 0, 32], atol=0.01)
    np.testing.assert_allclose(pair.prev_boxes[: len(expected[0])], expected[0] * 0.4 + [0, 32, 0, 32], atol=0.01)
    stills = JDEDataset(list_file, sequential=False)
    assert [len(s) for s in stills.sequences] == [1, 1]
    both = ConcatTrackingDataset([ds, MOTDataset([shared_data / "TUD-Stadtmitte"], keep=FrameRange(1, 2))])
    assert both.id_offsets == [0, ds.num_identities] and both.num_frames == 4


def test_jde_bad_row_says_what_was_expected(tmp_path: Path, shared_data: Path) -> None:
    list_file, _ = _write_jde_example(tmp_path, shared_data / "TUD-Stadtmitte")
    jde_label_path(tmp_path / "images" / "tud" / "img1" / "000001.jpg").write_text("0 1 0.5 0.5 0.1\n")
    with pytest.raises(ValueError, match="expected 6 values 'class id xc yc w h', got 5"):
        JDEDataset(list_file)

"""The torch image dataset: lazy decode, tv_tensors that move with transforms.v2, depth, workers;
and the contact sheet of `data preview`."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import run_cli
from test_ingest_images import BOXES, IMAGES, write_images, write_voc

torch = pytest.importorskip("torch")


@pytest.fixture()
def voc_file(tmp_path):
    rgbs = write_images(tmp_path / "imgs")
    write_voc(tmp_path / "imgs")
    out = tmp_path / "voc.h5"
    code, _, stderr = run_cli("ingest", "images", tmp_path / "imgs", "--labels", "voc", "-o", out)
    assert code == 0, stderr
    return out, rgbs


def _names():
    return sorted(f"{s}{e}" for s, (_, _, e) in IMAGES.items())


def test_items_decode_at_native_size_with_their_boxes(voc_file):
    from torchvision import tv_tensors

    from surgkit.data.image_dataset import ImageDataset

    path, rgbs = voc_file
    ds = ImageDataset(path)
    assert len(ds) == 3
    for i, fname in enumerate(_names()):
        img, t = ds[i]
        stem, ext = fname.rsplit(".", 1)
        h, w, _ = IMAGES[stem]
        assert isinstance(img, tv_tensors.Image) and tuple(img.shape) == (3, h, w) and img.dtype == torch.uint8
        if ext == "png":  # lossless: the source's pixels, in RGB order
            np.testing.assert_array_equal(img.permute(1, 2, 0).numpy(), rgbs[stem])
        assert isinstance(t["boxes"], tv_tensors.BoundingBoxes) and tuple(t["boxes"].canvas_size) == (h, w)
        want = [b for _, *b in BOXES[stem]]
        np.testing.assert_allclose(t["boxes"].numpy(), np.array(want, np.float32).reshape(-1, 4))
        assert t["labels"].min() >= 1  # 0 is the detectors' background
        assert t["image_id"] == i and t["episode"] == "images"


def test_a_horizontal_flip_moves_the_boxes(voc_file):
    from torchvision.transforms import v2

    from surgkit.data.image_dataset import ImageDataset

    path, _ = voc_file
    plain = ImageDataset(path)
    flipped = ImageDataset(path, transforms=v2.RandomHorizontalFlip(p=1.0))
    for i in range(len(plain)):
        (img, t), (fimg, ft) = plain[i], flipped[i]
        w = img.shape[-1]
        np.testing.assert_array_equal(fimg.numpy(), img.flip(-1).numpy())
        b, fb = t["boxes"].numpy(), ft["boxes"].numpy()
        np.testing.assert_allclose(fb[:, [0, 2]], w - b[:, [2, 0]])
        np.testing.assert_allclose(fb[:, [1, 3]], b[:, [1, 3]])


def test_worker_processes_give_the_same_items(voc_file):
    from torch.utils.data import DataLoader

    from surgkit.data.image_dataset import ImageDataset, collate

    path, _ = voc_file
    ds = ImageDataset(path)
    seq = [ds[i][0].numpy() for i in range(len(ds))]
    dl = DataLoader(ds, batch_size=2, num_workers=2, collate_fn=collate, multiprocessing_context="fork")
    got = [im.numpy() for imgs, _ in dl for im in imgs]
    assert len(got) == len(seq)
    for a, b in zip(got, seq):
        np.testing.assert_array_equal(a, b)


def test_items_and_bad_requests(voc_file):
    from surgkit.core.errors import SurgkitError
    from surgkit.data.image_dataset import ImageDataset

    path, _ = voc_file
    ds = ImageDataset(path, items=[("images", 2), ("images", 0)])
    assert [ds[k][1]["image_id"] for k in range(2)] == [2, 0]
    with pytest.raises(SurgkitError, match="out of range"):
        ImageDataset(path, items=[("images", 3)])
    with pytest.raises(SurgkitError, match="no depth"):
        ImageDataset(path, depth="separate")
    with pytest.raises(SurgkitError, match="must be one of"):
        ImageDataset(path, depth="alpha")


def test_depth_as_a_channel_and_as_a_tensor(tmp_path):
    import cv2

    from surgkit.data.image_dataset import ImageDataset

    write_images(tmp_path / "imgs")
    kp = tmp_path / "kp.csv"
    kp.write_text("file,x,y,visible\na_small.png,1.5,2.0,1\nb_tall.png,10,50,1\n")
    dd = tmp_path / "depth"
    dd.mkdir()
    for stem, (h, w, _) in IMAGES.items():
        assert cv2.imwrite(str(dd / f"{stem}.png"), np.full((h, w), 250, np.uint16))  # 250 mm
    out = tmp_path / "kp.h5"
    code, _, stderr = run_cli("ingest", "images", tmp_path / "imgs", "--labels", "keypoints", "--ann", kp,
                              "--depth-dir", dd, "-o", out)
    assert code == 0, stderr
    img, t = ImageDataset(out, depth="channel")[0]
    assert img.shape[0] == 4 and img.dtype == torch.float32
    assert float(img[:3].max()) <= 1.0
    np.testing.assert_allclose(img[3].numpy(), 0.25, atol=1e-4)
    img, t = ImageDataset(out, depth="separate")[0]
    assert img.shape[0] == 3 and tuple(t["depth"].shape) == (1, 30, 40)
    np.testing.assert_allclose(t["keypoints"].numpy()[0], [1.5, 2.0])
    assert t["keypoints_visible"].tolist()[0] == 2


def test_contact_sheet_draws_every_image(voc_file, tmp_path):
    import cv2

    path, _ = voc_file
    out = tmp_path / "sheet.png"
    code, stdout, stderr = run_cli("data", "preview", path, "--episode", "images", "-o", out)
    assert code == 0, stderr
    sheet = cv2.imread(str(out))
    assert sheet is not None and sheet.shape[0] >= 160 and sheet.shape[1] == 3 * 160
    assert "3 image(s)" in stdout and "6 boxes" in stdout
    code, _, stderr = run_cli("data", "preview", path, "--episode", "images", "-o", out)
    assert code == 2 and "exists" in stderr  # never overwritten without --force

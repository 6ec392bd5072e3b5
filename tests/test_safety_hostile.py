"""Hostile inputs: HDF5 files that point outside themselves, folders whose links leave them, XML with
entities, bags with a runaway clock or silent gaps. Each is one line on stderr and exit 2."""
import json
import shutil

import h5py
import numpy as np
import pytest
from conftest import run_cli

from surgkit.systems.gestures import synth

STREAM = "tool_distance_m"


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    d = tmp_path_factory.mktemp("h5")
    p = d / "good.h5"
    synth.write(p, users=1, trials=1, seed=1, stitches=1)
    with h5py.File(d / "other.h5", "w") as o:
        o["x"] = np.arange(100.0)
    return p


def _hostile(good, name, edit):
    """A copy of ``good`` whose first episode's tool_distance_m stream is replaced by ``edit``."""
    p = good.parent / name
    shutil.copy(good, p)
    with h5py.File(p, "r+") as h5:
        eps = h5["episodes"]
        s = eps[list(eps)[0]]["streams"]
        n = len(s[STREAM])
        del s[STREAM]
        edit(h5, s, n)
    return p


def _refused_everywhere(p, *words):
    for cmd in (["data", "validate", p], ["data", "info", p], ["train", "gesture", "--data", p, "--out",
                                                                 p.parent / f"run_{p.stem}", "--epochs", "1"]):
        code, out, err = run_cli(*cmd)
        assert code == 2, (cmd, out, err)
        assert len(err.strip().splitlines()) == 1 and "refused" in err, err
        for w in words:
            assert w in err, (w, err)
    assert not (p.parent / f"run_{p.stem}" / "gesture_run.json").exists()


def test_external_link_is_refused(good):
    p = _hostile(good, "ext.h5", lambda h5, s, n: s.__setitem__(STREAM, h5py.ExternalLink("other.h5", "/x")))
    _refused_everywhere(p, "external link", "other.h5", STREAM)


def test_external_raw_storage_is_refused(good):
    def edit(h5, s, n):
        (good.parent / "secret.bin").write_bytes(np.arange(n, dtype=np.float64).tobytes())
        s.create_dataset(STREAM, shape=(n,), dtype="f8", external=[("secret.bin", 0, 8 * n)])

    p = _hostile(good, "extraw.h5", edit)
    _refused_everywhere(p, "external file", "secret.bin", STREAM)


def test_virtual_dataset_is_refused(good):
    def edit(h5, s, n):
        lay = h5py.VirtualLayout(shape=(100,), dtype="f8")
        lay[:] = h5py.VirtualSource("other.h5", "x", shape=(100,))
        s.create_virtual_dataset(STREAM, lay)

    p = _hostile(good, "vds.h5", edit)
    _refused_everywhere(p, "virtual dataset", STREAM)


def test_soft_link_leaving_the_file_is_refused(good):
    def edit(h5, s, n):
        h5["zz"] = h5py.ExternalLink("other.h5", "/x")
        s[STREAM] = h5py.SoftLink("/zz")  # in-file by name, out of the file by what it reaches

    p = _hostile(good, "soft.h5", edit)
    _refused_everywhere(p, "soft link", "leaves the file", STREAM)


def test_dangling_soft_link_is_refused_and_an_inner_one_is_fine(good):
    def dangling(h5, s, n):
        s[STREAM] = h5py.SoftLink("/nowhere")

    _refused_everywhere(_hostile(good, "dangling.h5", dangling), "does not resolve")
    ok = good.parent / "inner.h5"
    shutil.copy(good, ok)
    with h5py.File(ok, "r+") as h5:
        s = h5["episodes"][list(h5["episodes"])[0]]["streams"]
        s["alias"] = h5py.SoftLink(s[STREAM].name)
    code, out, err = run_cli("data", "validate", ok)
    assert code == 0, err


# ------------------------------------------------------------------ image folders and VOC XML

def _png(path, h=8, w=10):
    import cv2

    cv2.imwrite(str(path), np.full((h, w, 3), 128, np.uint8))


def _voc(path, name="a.png", extra_head=""):
    path.write_text(f"""<?xml version="1.0"?>{extra_head}
<annotation><filename>{name}</filename><object><name>tool</name>
<bndbox><xmin>2</xmin><ymin>2</ymin><xmax>6</xmax><ymax>6</ymax></bndbox></object></annotation>
""")


def _one_line_refusal(args, *words):
    code, out, err = run_cli(*args)
    assert code == 2 and len(err.strip().splitlines()) == 1, (out, err)
    for w in words:
        assert w in err, (w, err)


def test_image_symlink_outside_the_folder_is_refused(tmp_path):
    (tmp_path / "imgs").mkdir()
    _png(tmp_path / "imgs" / "a.png")
    _png(tmp_path / "private.png")
    (tmp_path / "imgs" / "b.png").symlink_to(tmp_path / "private.png")
    _one_line_refusal(["ingest", "images", tmp_path / "imgs", "--labels", "none", "-o", tmp_path / "o.h5"],
                      "b.png", "outside the folder")
    assert not (tmp_path / "o.h5").exists()


def test_depth_and_voc_files_resolving_outside_their_folder_are_refused(tmp_path):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    _png(imgs / "a.png")
    _voc(imgs / "a.xml")
    depth = tmp_path / "depth"
    depth.mkdir()
    import cv2

    cv2.imwrite(str(tmp_path / "elsewhere.png"), np.ones((8, 10), np.uint16))
    (depth / "a.png").symlink_to(tmp_path / "elsewhere.png")
    _one_line_refusal(["ingest", "images", imgs, "--labels", "voc", "--depth-dir", depth, "-o", tmp_path / "o.h5"],
                      "depth", "outside the folder")
    ann = tmp_path / "ann"
    ann.mkdir()
    _voc(tmp_path / "secret.xml")
    (ann / "a.xml").symlink_to(tmp_path / "secret.xml")
    _one_line_refusal(["ingest", "images", imgs, "--labels", "voc", "--ann", ann, "-o", tmp_path / "o.h5"],
                      "a.xml", "outside the folder")
    # the same files copied in are read
    (ann / "a.xml").unlink()
    _voc(ann / "a.xml")
    code, out, err = run_cli("ingest", "images", imgs, "--labels", "voc", "--ann", ann, "-o", tmp_path / "o.h5")
    assert code == 0, err


def test_voc_xml_with_entities_is_refused(tmp_path):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    _png(imgs / "a.png")
    laughs = ('<!DOCTYPE lolz [<!ENTITY lol "lol"><!ENTITY lol2 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">'
              '<!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">]>')
    _voc(imgs / "a.xml", extra_head=laughs)
    _one_line_refusal(["ingest", "images", imgs, "--labels", "voc", "-o", tmp_path / "o.h5"], "a.xml", "DTD")
    secret = tmp_path / "secret.txt"
    secret.write_text("password")
    _voc(imgs / "a.xml", name="&xxe;", extra_head=f'<!DOCTYPE a [<!ENTITY xxe SYSTEM "file://{secret}">]>')
    _one_line_refusal(["ingest", "images", imgs, "--labels", "voc", "-o", tmp_path / "o.h5"], "a.xml", "refused")


# ------------------------------------------------------------------ ROS bags

def _bag(tmp_path, times_ns):
    from test_ingest_dvrk import TOPICS, write_bag

    mt = TOPICS["/PSM1/measured_cp"][0]
    return write_bag(tmp_path / "r.bag", topics={"/PSM1/measured_cp": (mt, np.asarray(times_ns, np.int64))},
                     extra_string_topic=False)


def test_bag_whose_clock_would_explode_is_refused(tmp_path):
    from test_ingest_dvrk import T0_NS

    t = T0_NS + np.arange(60, dtype=np.int64) * 10_000_000
    t[-1] = T0_NS + 86_400 * 10**9  # one stamp a day later: 8.6 million rows at 100 Hz from 60 messages
    _one_line_refusal(["ingest", "dvrk-bag", _bag(tmp_path, t), "-o", tmp_path / "o.h5"], "clock", "60 messages")
    assert not (tmp_path / "o.h5").exists()


def test_bag_gaps_are_recorded_and_max_gap_refuses_them(tmp_path):
    from test_ingest_dvrk import T0_NS

    t = T0_NS + np.arange(60, dtype=np.int64) * 10_000_000
    t[30:] += 500_000_000  # half a second without messages
    bag = _bag(tmp_path, t)
    code, out, err = run_cli("ingest", "dvrk-bag", bag, "-o", tmp_path / "o.h5")
    assert code == 0, err
    with h5py.File(tmp_path / "o.h5") as h5:
        a = h5["episodes"]["r"].attrs
        topics = json.loads(a["topics"])
        assert json.loads(a["gaps"]) == {"/PSM1/measured_cp": 1}
    meta = topics["/PSM1/measured_cp"]
    assert meta["max_gap_s"] == pytest.approx(0.51) and meta["gaps_s"] == [[pytest.approx(0.29), pytest.approx(0.51)]]
    _one_line_refusal(["ingest", "dvrk-bag", bag, "-o", tmp_path / "p.h5", "--max-gap", "0.2"], "gap", "--max-gap")
    code, out, err = run_cli("ingest", "dvrk-bag", bag, "-o", tmp_path / "q.h5", "--max-gap", "0.6")
    assert code == 0, err


def test_global_heap_that_hdf5_would_walk_forever_is_refused(good, tmp_path):
    """A free-space object of size 0 in a global heap collection makes HDF5 loop forever reading any
    variable-length string of the file (found by the fuzzer: ``data frames`` hung at 100 % CPU)."""
    import struct
    import subprocess
    import sys

    raw = bytearray(good.read_bytes())
    at = raw.find(b"GCOL")
    assert at >= 0 and raw[at + 4] == 1
    end = at + struct.unpack("<Q", raw[at + 8:at + 16])[0]
    p = at + 16
    while struct.unpack("<H", raw[p:p + 2])[0] != 0:  # walk to the free-space object
        p += 16 + ((struct.unpack("<Q", raw[p + 8:p + 16])[0] + 7) & ~7)
        assert p < end
    raw[p + 8:p + 16] = (0).to_bytes(8, "little")
    bad = tmp_path / "heap.h5"
    bad.write_bytes(bytes(raw))
    # in a child process with a timeout: should the check regress, the test fails instead of hanging
    for cmd in (["data", "info", str(bad)], ["data", "validate", str(bad)]):
        r = subprocess.run([sys.executable, "-m", "surgkit", *cmd], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "global heap" in r.stderr, r.stderr
    # the untouched file passes the same check
    from surgkit.data.h5safety import check_global_heaps

    check_global_heaps(good)
